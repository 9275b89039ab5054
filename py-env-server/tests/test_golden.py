"""Golden vectors written by the Rust proto crate (`cargo test -p autombpo-proto golden`): the
Python codec must decode each env-server frame to the value Rust recorded and re-encode it to
the identical bytes.  A missing golden folder is a failure, not a skip: CI generates it first.
"""

from __future__ import annotations

import json
import math
import os
import struct
from pathlib import Path

import numpy as np
import pytest

from autombpo_env_server.codec import FORMAT_VERSION, MESSAGES, DecodeError, EnvStepManyReply, EnvStepReply, ErrorCode, ErrorReply, decode

GOLDEN_DIR = Path(os.environ.get("AUTOMBPO_GOLDEN_DIR", Path(__file__).resolve().parents[2] / "proto" / "golden"))
PYTHON_KINDS = {1, *range(20, 32)}


def same_value(ours, theirs, path="value") -> list[str]:
    """Differences between our serde_json-shaped value and Rust's; floats compare as float32
    (serde_json may print an f32 with more or fewer digits than Python)."""
    if isinstance(ours, dict):
        if not isinstance(theirs, dict):
            # A field-less struct is {} or, as a unit struct, null.
            return [] if not ours and theirs is None else [f"{path}: {theirs!r} is not an object"]
        if set(ours) != set(theirs):
            return [f"{path}: fields {sorted(theirs)} != {sorted(ours)}"]
        return [d for k in ours for d in same_value(ours[k], theirs[k], f"{path}.{k}")]
    if isinstance(ours, list):
        if not isinstance(theirs, list) or len(ours) != len(theirs):
            return [f"{path}: {theirs!r} is not a list of {len(ours)}"]
        return [d for i, (a, b) in enumerate(zip(ours, theirs)) for d in same_value(a, b, f"{path}[{i}]")]
    if isinstance(ours, bool) or isinstance(theirs, bool):
        return [] if ours is theirs else [f"{path}: {theirs!r} != {ours!r}"]
    if isinstance(ours, float) or isinstance(theirs, float):
        if ours is None or theirs is None:
            return [] if ours is None and theirs is None else [f"{path}: {theirs!r} != {ours!r}"]
        if isinstance(theirs, (int, float)) and np.float32(theirs) == np.float32(ours):
            return []
        return [f"{path}: {theirs!r} != {ours!r} as float32"]
    return [] if ours == theirs and type(ours) is type(theirs) else [f"{path}: {theirs!r} != {ours!r}"]


def check_golden(golden_dir: Path) -> tuple[int, list[str]]:
    """Check every env-server entry of ``golden_dir``; return (entries checked, failures)."""
    index_path = golden_dir / "index.json"
    assert index_path.is_file(), f"{index_path} missing: run `cargo test -p autombpo-proto golden` first"
    index = json.loads(index_path.read_text())
    assert isinstance(index, list) and index, f"{index_path} is not a non-empty JSON list"
    failures: list[str] = []
    checked = 0
    for entry in index:
        name, kind = entry["name"], entry["kind"]
        if kind not in PYTHON_KINDS:
            continue
        checked += 1
        frame = (golden_dir / entry["file"]).read_bytes()
        head = struct.unpack_from("<HH", frame) if len(frame) >= 4 else None
        if head != (FORMAT_VERSION, kind):
            failures.append(f"{name}: header {head} != ({FORMAT_VERSION}, {kind})")
            continue
        try:
            msg = decode(frame, MESSAGES[kind])
        except DecodeError as e:
            failures.append(f"{name}: does not decode: {e}")
            continue
        failures += [f"{name}: {d}" for d in same_value(msg.to_value(), entry["value"])]
        if msg.encode() != frame:
            failures.append(f"{name}: re-encoding gives {msg.encode().hex()}, golden is {frame.hex()}")
        try:
            from_json = MESSAGES[kind].from_value(entry["value"]).encode()
        except (KeyError, TypeError, ValueError) as e:
            failures.append(f"{name}: cannot build from its JSON value: {e!r}")
            continue
        if from_json != frame:
            failures.append(f"{name}: encoding its JSON value gives {from_json.hex()}, golden is {frame.hex()}")
    return checked, failures


def test_golden_vectors_from_rust():
    checked, failures = check_golden(GOLDEN_DIR)
    assert not failures, "\n".join(failures)
    kinds = {e["kind"] for e in json.loads((GOLDEN_DIR / "index.json").read_text())}
    missing = PYTHON_KINDS - kinds
    assert not missing, f"golden vectors lack kinds {sorted(missing)}"
    assert checked >= len(PYTHON_KINDS)


def write_golden(d: Path, entries: list[tuple[str, bytes, int, object]]) -> None:
    index = []
    for name, frame, kind, value in entries:
        (d / f"{name}.bin").write_bytes(frame)
        index.append({"name": name, "file": f"{name}.bin", "kind": kind, "value": value})
    (d / "index.json").write_text(json.dumps(index))


def hand_made_entries():
    # Bytes and values written the way the Rust side writes them (serde_json of the message),
    # independently of the codec.
    V = FORMAT_VERSION
    step_reply = struct.pack("<HHQQffBB", V, 25, 7, 4, 0.1, -1.5, 1, 0)
    many = struct.pack("<HHQI", V, 27, 2, 0) + struct.pack("<QQfBB", 7, 0, 2.0, 0, 1)
    many += struct.pack("<IIQ", 1, 5, 3) + b"bad"
    return [
        ("step_reply", step_reply, 25, {"handle": 7, "obs": [0.1], "reward": -1.5, "terminated": True, "truncated": False}),
        (
            "step_many_reply",
            many,
            27,
            {
                "results": [
                    {"Ok": {"handle": 7, "obs": [], "reward": 2.0, "terminated": False, "truncated": True}},
                    {"Err": {"code": "UnknownHandle", "message": "bad"}},
                ]
            },
        ),
        ("status_request", struct.pack("<HH", V, 30), 30, None),
        ("make_request", struct.pack("<HHQQB", V, 20, 0, 0, 0), 20, {"client": "", "env": "", "seed": None}),
        ("assign_request", struct.pack("<HH", V, 10) + b"ignored", 10, {"anything": 1}),
    ]


def test_checker_accepts_matching_vectors(tmp_path):
    write_golden(tmp_path, hand_made_entries())
    checked, failures = check_golden(tmp_path)
    assert failures == [] and checked == 4


@pytest.mark.parametrize(
    "corrupt",
    ["value", "bytes", "kind", "float", "variant"],
)
def test_checker_rejects_mismatches(tmp_path, corrupt):
    entries = hand_made_entries()
    name, frame, kind, value = entries[0]
    if corrupt == "value":
        value = {**value, "handle": 8}
    elif corrupt == "bytes":
        frame = frame[:-1] + b"\x01"
    elif corrupt == "kind":
        kind = 23
    elif corrupt == "float":
        value = {**value, "obs": [0.1000001]}
    entries[0] = (name, frame, kind, value)
    if corrupt == "variant":
        n, f, k, v = entries[1]
        entries[1] = (n, f, k, {"results": [{"Err": v["results"][0]["Ok"]}, v["results"][1]]})
    write_golden(tmp_path, entries)
    _, failures = check_golden(tmp_path)
    assert failures, f"corruption {corrupt!r} went unnoticed"


def test_checker_fails_without_golden_folder(tmp_path):
    with pytest.raises(AssertionError, match="missing"):
        check_golden(tmp_path / "nope")


def test_float32_comparison_is_exact_in_float32():
    assert same_value([0.1], [0.10000000149011612]) == []
    assert same_value([0.1], [0.1000001]) != []
    assert same_value({"r": math.nan}, {"r": None}) != []
    assert same_value({"r": None}, {"r": None}) == []
    assert same_value({"t": True}, {"t": 1}) != []
    # Values built from the codec itself agree with their own to_value.
    msg = EnvStepManyReply([EnvStepReply(1, np.array([0.1], "<f4"), 0.3, False, False), ErrorReply(ErrorCode.Full, "f")])
    assert same_value(msg.to_value(), json.loads(json.dumps(msg.to_value()))) == []

"""The committed tables and summaries regenerate from the committed results with the same
numbers (docs/study/protocol-{1,2}/results/ -> summary.json, table.md and docs/study/summary.json),
so a change to a statistic fails here; and the study summary holds the current protocols only,
each field documented in docs/study/SUMMARY.md, the withdrawn run under `withdrawn`."""

import json
import re
import shutil
from pathlib import Path

import pytest

from autombpo_study import protocol1, protocol2, summary

STUDY = Path(__file__).resolve().parents[2] / "docs" / "study"


@pytest.fixture(scope="module")
def regenerated(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("study")
    shutil.copy(STUDY / "summary.json", out / "summary.json")
    protocol1.report(STUDY / "protocol-1", STUDY / "protocol-1" / "durations.tsv", out / "protocol-1")
    protocol2.report(STUDY / "protocol-2", STUDY / "protocol-2" / "durations.tsv", out / "protocol-2")
    return out


def committed_commits(new: dict, old: dict) -> dict:
    """`new` with the protocols' commits as committed where git could not name them (a checkout
    without the history that added the protocol files)."""
    for key in ("protocol_1", "protocol_2"):
        section = new.get(key, new)
        if section.get("protocol_commit") is None:
            section["protocol_commit"] = old.get(key, old)["protocol_commit"]
    return new


@pytest.mark.parametrize("protocol", ["protocol-1", "protocol-2"])
def test_a_protocols_summary_and_table_regenerate_unchanged(regenerated: Path, protocol: str) -> None:
    old = json.loads((STUDY / protocol / "summary.json").read_text())
    new = json.loads((regenerated / protocol / "summary.json").read_text())
    if new["protocol_commit"] is None:
        new["protocol_commit"] = old["protocol_commit"]
    assert new == old
    assert (regenerated / protocol / "table.md").read_text() == (STUDY / protocol / "table.md").read_text()


def test_the_study_summary_regenerates_unchanged(regenerated: Path) -> None:
    old = json.loads((STUDY / "summary.json").read_text())
    new = json.loads((regenerated / "summary.json").read_text())
    assert committed_commits(new, old) == old


def test_the_primary_numbers_are_the_frozen_ones() -> None:
    """The protocols' decisions as first reported (docs/study/README.md), whatever is regenerated."""
    study = json.loads((STUDY / "summary.json").read_text())
    pooled = study["protocol_1"]["arms"]["autombpo"]
    assert pooled["final_mean"] == pytest.approx(-360.0, abs=0.05) and pooled["p_vs_mbpo"] == pytest.approx(0.044, abs=5e-4)
    primary = study["protocol_2"]["primary"]
    assert primary["mean_difference"] == pytest.approx(-123.4, abs=0.05)
    assert primary["paired_p"] == pytest.approx(0.0241, abs=5e-5)


def test_the_study_summary_holds_no_withdrawn_key_at_its_top() -> None:
    study = json.loads((STUDY / "summary.json").read_text())
    # Protocol 3's headline is there once its report has run, and only then.
    reported = (STUDY / "protocol-3" / "summary.json").exists()
    assert list(study) == [k for k in summary.TOP_LEVEL if k != "protocol_3" or reported]
    assert not set(study) & set(summary.WITHDRAWN_KEYS)
    withdrawn = study["withdrawn"][summary.WITHDRAWN]
    assert set(summary.WITHDRAWN_KEYS) <= set(withdrawn) and withdrawn["p_value"] == pytest.approx(0.0138, abs=1e-4)


def test_every_field_of_the_study_summary_is_documented() -> None:
    study = json.loads((STUDY / "summary.json").read_text())
    doc = (STUDY / "SUMMARY.md").read_text()
    documented = set(re.findall(r"`([A-Za-z0-9_]+)`", doc))
    fields = set(study)
    for key in ("protocol_1", "protocol_2"):
        fields |= set(study[key]) | {k for row in study[key]["arms"].values() for k in row}
        fields |= {k for p in study[key]["improvement"] for k in p}
    fields |= set(study["withdrawn"]) | set(study["withdrawn"][summary.WITHDRAWN])
    if "protocol_3" in study:
        fields |= protocol_3_fields(study["protocol_3"])
    assert not fields - documented, f"not in docs/study/SUMMARY.md: {sorted(fields - documented)}"


def protocol_3_fields(section: dict) -> set[str]:
    """Every field name of protocol 3's headline, at each level (tests/test_protocol3.py checks them on
    made-up results until its own land)."""
    fields = set(section) | set(section["decision"]) | set(section["ablation"])
    fields |= {k for part in ("phases", "primary", "arms") for entry in section[part].values() for k in entry}
    tests = [section["ablation"][k] for k in ("A1", "A2") if k in section["ablation"]]
    return fields | {k for t in tests for k in (*t, *t["machine_sharing"])}

"""The AutoMBPO wire format (proto/WIRE.md, format version 2) for the env-server messages.

A frame is ``u16 LE version | u16 LE kind | body``; the body is bincode 2 with fixed-width
little-endian integers.  Every message is a dataclass whose layout is declared once, as a list
of ``(field name, field type)``; the same declaration drives the binary encoder, the decoder and
the serde_json-shaped value used by the golden-vector tests, so the three cannot disagree.

Decoding never raises anything but :class:`DecodeError` for any input bytes: every read is
bounds-checked, and element counts are checked against the bytes that remain before anything is
allocated, so a claimed length of 2**64 - 1 costs nothing.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field, fields
from enum import IntEnum
from typing import Any, ClassVar

import numpy as np

FORMAT_VERSION = 2
DEFAULT_MAX_PAYLOAD_BYTES = 16 * 1024 * 1024

_HEADER = struct.Struct("<HH")
HEADER_SIZE = _HEADER.size


class ErrorCode(IntEnum):
    """``ErrorCode`` of WIRE.md.  Member names are the Rust variant names on purpose: they are
    also the strings serde_json writes, which the golden vectors compare against."""

    Malformed = 0
    VersionMismatch = 1
    WrongKind = 2
    TooLarge = 3
    UnknownEnv = 4
    UnknownHandle = 5
    BadAction = 6
    Full = 7
    Closed = 8
    NeedsReset = 9
    InvalidArgument = 10
    Internal = 11
    NotAssigned = 12
    Unavailable = 13


class Kind(IntEnum):
    """Message kinds (the frame's second u16), every kind of proto's codec (checked against
    proto/golden/facts.json).  Kinds 10-17 and 40-43 belong to the learner and are not
    implemented here; they are listed so that an env server can name them in an error."""

    ErrorReply = 1
    AssignRequest = 10
    AssignReply = 11
    ActRequest = 12
    ActReply = 13
    SubmitRequest = 14
    SubmitAck = 15
    FailureReport = 16
    FailureAck = 17
    EnvMakeRequest = 20
    EnvMakeReply = 21
    EnvResetRequest = 22
    EnvResetReply = 23
    EnvStepRequest = 24
    EnvStepReply = 25
    EnvStepManyRequest = 26
    EnvStepManyReply = 27
    EnvCloseRequest = 28
    EnvCloseReply = 29
    EnvStatusRequest = 30
    EnvStatusReply = 31
    PbtReport = 40
    PbtReply = 41
    SnapshotRequest = 42
    SnapshotReply = 43


class WireError(Exception):
    """An error that is an ErrorReply's two fields, ``code`` and ``message``: raised as one of
    its kinds, by where it arose (bytes here, a refused request on a server, a reply at a
    client), so a handler catches the kind it answers."""

    def __init__(self, code: ErrorCode, message: str):
        super().__init__(f"{code.name}: {message}")
        self.code = code
        self.message = message


class DecodeError(WireError):
    """Bytes that are not a valid frame.  ``code`` is what a server puts in its ErrorReply."""


class EncodeError(ValueError):
    """A message that cannot be put on the wire (a value out of its integer range, a 2-D array,
    a field of the wrong type).  This is a bug in the caller, never caused by a peer."""


class _Reader:
    """A bounds-checked cursor over one frame."""

    __slots__ = ("buf", "pos", "end")

    def __init__(self, buf: bytes, pos: int):
        self.buf = buf
        self.pos = pos
        self.end = len(buf)

    def take(self, n: int) -> int:
        """Reserve ``n`` bytes and return where they start."""
        start = self.pos
        if n > self.end - start:
            raise DecodeError(
                ErrorCode.Malformed,
                f"truncated: need {n} bytes at offset {start}, {self.end - start} left",
            )
        self.pos = start + n
        return start

    def remaining(self) -> int:
        return self.end - self.pos


class _Type:
    """A field type: how it is read, written, and shown as serde_json would show it."""

    # The fewest bytes one value can occupy; a Vec of n elements needs n * min_size bytes,
    # which lets the decoder reject an absurd element count before looping.
    min_size = 1

    def read(self, r: _Reader) -> Any:
        raise NotImplementedError

    def write(self, out: bytearray, v: Any) -> None:
        raise NotImplementedError

    def to_value(self, v: Any) -> Any:
        return v

    def from_value(self, j: Any) -> Any:
        return j


class _Int(_Type):
    def __init__(self, fmt: str, name: str):
        self.s = struct.Struct("<" + fmt)
        self.min_size = self.s.size
        self.name = name

    def read(self, r: _Reader) -> int:
        return self.s.unpack_from(r.buf, r.take(self.min_size))[0]

    def write(self, out: bytearray, v: Any) -> None:
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
            raise EncodeError(f"{self.name} field needs an int, got {type(v).__name__}")
        try:
            out += self.s.pack(v)
        except struct.error as e:
            raise EncodeError(f"{v!r} does not fit in {self.name}: {e}") from None

    def from_value(self, j: Any) -> int:
        return int(j)


class _Float(_Type):
    def __init__(self, fmt: str, name: str):
        self.s = struct.Struct("<" + fmt)
        self.min_size = self.s.size
        self.name = name

    def read(self, r: _Reader) -> float:
        return self.s.unpack_from(r.buf, r.take(self.min_size))[0]

    def write(self, out: bytearray, v: Any) -> None:
        try:
            out += self.s.pack(v)
        except (struct.error, TypeError, OverflowError) as e:
            raise EncodeError(f"{v!r} is not a {self.name}: {e}") from None

    def to_value(self, v: float) -> float | None:
        # serde_json writes non-finite floats as null.
        return v if math.isfinite(v) else None

    def from_value(self, j: Any) -> float:
        return math.nan if j is None else float(j)


class _Bool(_Type):
    min_size = 1

    def read(self, r: _Reader) -> bool:
        b = r.buf[r.take(1)]
        if b > 1:
            raise DecodeError(ErrorCode.Malformed, f"bool byte {b} at offset {r.pos - 1}")
        return b == 1

    def write(self, out: bytearray, v: Any) -> None:
        out.append(1 if v else 0)


_U64 = struct.Struct("<Q")
_U32 = struct.Struct("<I")


class _String(_Type):
    min_size = 8

    def read(self, r: _Reader) -> str:
        n = _U64.unpack_from(r.buf, r.take(8))[0]
        start = r.take(n)
        try:
            return r.buf[start : start + n].decode("utf-8")
        except UnicodeDecodeError as e:
            raise DecodeError(ErrorCode.Malformed, f"invalid UTF-8 in string at offset {start}: {e}") from None

    def write(self, out: bytearray, v: Any) -> None:
        if not isinstance(v, str):
            raise EncodeError(f"string field needs a str, got {type(v).__name__}")
        b = v.encode("utf-8")
        out += _U64.pack(len(b))
        out += b


class _F32s(_Type):
    """``F32s``: u64 *byte* length, then raw little-endian f32 values."""

    min_size = 8
    _EMPTY = np.empty(0, dtype="<f4")
    _EMPTY.flags.writeable = False

    def read(self, r: _Reader) -> np.ndarray:
        nbytes = _U64.unpack_from(r.buf, r.take(8))[0]
        if nbytes % 4:
            raise DecodeError(ErrorCode.Malformed, f"F32s byte length {nbytes} is not a multiple of 4")
        start = r.take(nbytes)
        if nbytes == 0:
            return self._EMPTY
        # A read-only view into the frame: no copy, and nobody can mutate a peer's bytes.
        return np.frombuffer(r.buf, dtype="<f4", count=nbytes // 4, offset=start)

    def write(self, out: bytearray, v: Any) -> None:
        try:
            arr = np.asarray(v, dtype="<f4")
        except (TypeError, ValueError) as e:
            raise EncodeError(f"F32s field needs numbers: {e}") from None
        if arr.ndim != 1:
            raise EncodeError(f"F32s field needs a 1-D array, got shape {arr.shape}")
        b = arr.tobytes()
        out += _U64.pack(len(b))
        out += b

    def to_value(self, v: np.ndarray) -> list:
        return [x if math.isfinite(x) else None for x in np.asarray(v, dtype=np.float64).tolist()]

    def from_value(self, j: Any) -> np.ndarray:
        return np.array([math.nan if x is None else x for x in j], dtype="<f4")


class _Option(_Type):
    min_size = 1

    def __init__(self, inner: _Type):
        self.inner = inner

    def read(self, r: _Reader) -> Any:
        tag = r.buf[r.take(1)]
        if tag == 0:
            return None
        if tag == 1:
            return self.inner.read(r)
        raise DecodeError(ErrorCode.Malformed, f"Option tag {tag} at offset {r.pos - 1}")

    def write(self, out: bytearray, v: Any) -> None:
        if v is None:
            out.append(0)
        else:
            out.append(1)
            self.inner.write(out, v)

    def to_value(self, v: Any) -> Any:
        return None if v is None else self.inner.to_value(v)

    def from_value(self, j: Any) -> Any:
        return None if j is None else self.inner.from_value(j)


class _Vec(_Type):
    min_size = 8

    def __init__(self, inner: _Type):
        self.inner = inner

    def read(self, r: _Reader) -> list:
        n = _U64.unpack_from(r.buf, r.take(8))[0]
        if n * max(1, self.inner.min_size) > r.remaining():
            raise DecodeError(
                ErrorCode.Malformed, f"Vec of {n} elements cannot fit in the {r.remaining()} bytes left"
            )
        read = self.inner.read
        return [read(r) for _ in range(n)]

    def write(self, out: bytearray, v: Any) -> None:
        out += _U64.pack(len(v))
        write = self.inner.write
        for x in v:
            write(out, x)

    def to_value(self, v: list) -> list:
        return [self.inner.to_value(x) for x in v]

    def from_value(self, j: Any) -> list:
        return [self.inner.from_value(x) for x in j]


class _UnitEnum(_Type):
    """A fieldless enum: u32 variant index; serde_json shows the variant name."""

    min_size = 4

    def __init__(self, enum: type[IntEnum]):
        self.enum = enum

    def read(self, r: _Reader) -> IntEnum:
        i = _U32.unpack_from(r.buf, r.take(4))[0]
        try:
            return self.enum(i)
        except ValueError:
            raise DecodeError(ErrorCode.Malformed, f"unknown {self.enum.__name__} index {i}") from None

    def write(self, out: bytearray, v: Any) -> None:
        try:
            out += _U32.pack(self.enum(v))
        except ValueError:
            raise EncodeError(f"{v!r} is not a {self.enum.__name__}") from None

    def to_value(self, v: IntEnum) -> str:
        return self.enum(v).name

    def from_value(self, j: Any) -> IntEnum:
        return self.enum[j]


class _Struct(_Type):
    """A message nested in another one: its body only, no frame header."""

    def __init__(self, cls: type[Message]):
        self.cls = cls

    @property
    def min_size(self) -> int:  # type: ignore[override]
        return sum(t.min_size for _, t in self.cls._LAYOUT)

    def read(self, r: _Reader) -> Message:
        return self.cls._read_body(r)

    def write(self, out: bytearray, v: Any) -> None:
        if not isinstance(v, self.cls):
            raise EncodeError(f"expected {self.cls.__name__}, got {type(v).__name__}")
        v._write_body(out)

    def to_value(self, v: Message) -> dict:
        return v.to_value()

    def from_value(self, j: Any) -> Message:
        return self.cls.from_value(j)


class _Union(_Type):
    """A data-carrying enum whose every variant holds one struct (``StepResult``).  In Python a
    value is simply an instance of one of the variant classes; serde_json tags it externally,
    as ``{"Ok": {...}}``."""

    min_size = 4

    def __init__(self, variants: list[tuple[str, type[Message]]]):
        self.variants = variants
        self.index_of = {cls: i for i, (_, cls) in enumerate(variants)}

    def read(self, r: _Reader) -> Message:
        i = _U32.unpack_from(r.buf, r.take(4))[0]
        if i >= len(self.variants):
            raise DecodeError(ErrorCode.Malformed, f"unknown variant index {i}")
        return self.variants[i][1]._read_body(r)

    def write(self, out: bytearray, v: Any) -> None:
        i = self.index_of.get(type(v))
        if i is None:
            raise EncodeError(f"{type(v).__name__} is not a variant of {[c.__name__ for _, c in self.variants]}")
        out += _U32.pack(i)
        v._write_body(out)

    def to_value(self, v: Message) -> dict:
        name = self.variants[self.index_of[type(v)]][0]
        return {name: v.to_value()}

    def from_value(self, j: Any) -> Message:
        if not isinstance(j, dict) or len(j) != 1:
            raise ValueError(f"externally tagged enum value must be a one-key object, got {j!r}")
        (name, inner), = j.items()
        for vname, cls in self.variants:
            if vname == name:
                return cls.from_value(inner)
        raise ValueError(f"unknown variant {name!r}")


U8 = _Int("B", "u8")
U16 = _Int("H", "u16")
U32 = _Int("I", "u32")
U64 = _Int("Q", "u64")
I32 = _Int("i", "i32")
I64 = _Int("q", "i64")
F32 = _Float("f", "f32")
F64 = _Float("d", "f64")
BOOL = _Bool()
STRING = _String()
F32S = _F32s()


class Message:
    """Base of every frame-able message.  Subclasses are dataclasses that set ``KIND`` and
    ``_LAYOUT``; the layout order is the wire order and must match the Rust struct."""

    KIND: ClassVar[Kind]
    _LAYOUT: ClassVar[list[tuple[str, _Type]]]

    def _write_body(self, out: bytearray) -> None:
        for name, t in self._LAYOUT:
            t.write(out, getattr(self, name))

    @classmethod
    def _read_body(cls, r: _Reader) -> Message:
        return cls(*[t.read(r) for _, t in cls._LAYOUT])

    def encode(self) -> bytes:
        out = bytearray(_HEADER.pack(FORMAT_VERSION, self.KIND))
        self._write_body(out)
        return bytes(out)

    def to_value(self) -> dict:
        return {name: t.to_value(getattr(self, name)) for name, t in self._LAYOUT}

    @classmethod
    def from_value(cls, j: Any) -> Message:
        if j is None and not cls._LAYOUT:
            # serde_json shows a field-less struct as {} and a unit struct as null.
            return cls()
        return cls(*[t.from_value(j[name]) for name, t in cls._LAYOUT])

    def __eq__(self, other: object) -> bool:
        # Equal means equal on the wire: numpy fields make field-wise == ambiguous, and bitwise
        # equality is what the tests and the determinism guarantees are about.
        if type(other) is not type(self):
            return NotImplemented
        a, b = bytearray(), bytearray()
        self._write_body(a)
        other._write_body(b)
        return a == b

    __hash__ = None  # type: ignore[assignment]


def _message(kind: Kind, layout: list[tuple[str, _Type]]):
    """Class decorator: register a dataclass as the message of ``kind`` with ``layout``."""

    def wrap(cls):
        cls = dataclass(eq=False)(cls)
        names = [f.name for f in fields(cls)]
        if names != [n for n, _ in layout]:
            raise TypeError(f"{cls.__name__}: dataclass fields {names} differ from the wire layout")
        cls.KIND = kind
        cls._LAYOUT = layout
        MESSAGES[kind] = cls
        return cls

    return wrap


MESSAGES: dict[int, type[Message]] = {}


@_message(Kind.ErrorReply, [("code", _UnitEnum(ErrorCode)), ("message", STRING)])
class ErrorReply(Message):
    code: ErrorCode
    message: str


@_message(Kind.EnvMakeRequest, [("client", STRING), ("env", STRING), ("seed", _Option(U64))])
class EnvMakeRequest(Message):
    client: str
    env: str
    seed: int | None = None


@_message(
    Kind.EnvMakeReply,
    [
        ("handle", U64),
        ("env", STRING),
        ("obs_dim", U32),
        ("act_dim", U32),
        ("act_low", F32S),
        ("act_high", F32S),
        ("max_episode_steps", U32),
    ],
)
class EnvMakeReply(Message):
    handle: int
    env: str
    obs_dim: int
    act_dim: int
    act_low: np.ndarray
    act_high: np.ndarray
    max_episode_steps: int


@_message(Kind.EnvResetRequest, [("handle", U64), ("seed", _Option(U64))])
class EnvResetRequest(Message):
    handle: int
    seed: int | None = None


@_message(Kind.EnvResetReply, [("handle", U64), ("obs", F32S)])
class EnvResetReply(Message):
    handle: int
    obs: np.ndarray


# The step messages are decoded/encoded once per env per step, so they have hand-fused
# fast paths (one struct call instead of one per field).  Each handles only the well-formed,
# common case and otherwise defers to the generic layout code, which produces the errors;
# test_codec checks both paths give the same bytes and the same errors.
_STEP_HEAD = struct.Struct("<QQ")  # u64 handle, u64 F32s byte length
_STEP_TAIL = struct.Struct("<f??")  # reward, terminated, truncated
_F4 = np.dtype("<f4")


@_message(Kind.EnvStepRequest, [("handle", U64), ("action", F32S)])
class EnvStepRequest(Message):
    handle: int
    action: np.ndarray

    @classmethod
    def _read_body(cls, r: _Reader) -> EnvStepRequest:
        pos = r.pos
        if r.end - pos >= _STEP_HEAD.size:
            handle, nbytes = _STEP_HEAD.unpack_from(r.buf, pos)
            start = pos + _STEP_HEAD.size
            if nbytes % 4 == 0 and nbytes <= r.end - start:
                r.pos = start + nbytes
                if nbytes == 0:
                    return cls(handle, _F32s._EMPTY)
                return cls(handle, np.frombuffer(r.buf, dtype=_F4, count=nbytes // 4, offset=start))
        return super()._read_body(r)  # type: ignore[return-value]


@_message(
    Kind.EnvStepReply,
    [("handle", U64), ("obs", F32S), ("reward", F32), ("terminated", BOOL), ("truncated", BOOL)],
)
class EnvStepReply(Message):
    handle: int
    obs: np.ndarray
    reward: float
    terminated: bool
    truncated: bool

    def _write_body(self, out: bytearray) -> None:
        obs, handle, reward = self.obs, self.handle, self.reward
        if type(handle) is int and type(reward) is float and type(obs) is np.ndarray and obs.dtype == _F4 and obs.ndim == 1:
            b = obs.tobytes()
            try:
                # Both packed before anything is appended, so a failure leaves `out` untouched.
                head = _STEP_HEAD.pack(handle, len(b))
                tail = _STEP_TAIL.pack(reward, self.terminated, self.truncated)
            except (struct.error, OverflowError):
                pass  # out of range: the generic path raises the EncodeError
            else:
                out += head
                out += b
                out += tail
                return
        super()._write_body(out)


@_message(Kind.EnvStepManyRequest, [("steps", _Vec(_Struct(EnvStepRequest)))])
class EnvStepManyRequest(Message):
    steps: list[EnvStepRequest] = field(default_factory=list)


# StepResult = enum { 0: Ok(EnvStepReply), 1: Err(ErrorReply) }: an item is one of the two classes.
StepResult = EnvStepReply | ErrorReply


@_message(
    Kind.EnvStepManyReply,
    [("results", _Vec(_Union([("Ok", EnvStepReply), ("Err", ErrorReply)])))],
)
class EnvStepManyReply(Message):
    results: list[StepResult] = field(default_factory=list)


@_message(Kind.EnvCloseRequest, [("handle", U64)])
class EnvCloseRequest(Message):
    handle: int


@_message(Kind.EnvCloseReply, [("handle", U64)])
class EnvCloseReply(Message):
    handle: int


@_message(Kind.EnvStatusRequest, [])
class EnvStatusRequest(Message):
    pass


@_message(
    Kind.EnvStatusReply,
    [("server", STRING), ("envs_open", U32), ("max_envs", U32), ("steps_network", U64), ("steps_local", U64)],
)
class EnvStatusReply(Message):
    server: str
    envs_open: int
    max_envs: int
    # Env steps served since the server started (a step-many counts its stepped items), by the
    # session they came in on: the network one, and the router-free --local-listen one.
    steps_network: int
    steps_local: int


def decode_header(buf: bytes, max_bytes: int = DEFAULT_MAX_PAYLOAD_BYTES) -> int:
    """Check size and version; return the frame's kind."""
    if len(buf) > max_bytes:
        raise DecodeError(ErrorCode.TooLarge, f"frame of {len(buf)} bytes exceeds the {max_bytes}-byte limit")
    if len(buf) < HEADER_SIZE:
        raise DecodeError(ErrorCode.Malformed, f"frame of {len(buf)} bytes is shorter than its 4-byte header")
    version, kind = _HEADER.unpack_from(buf, 0)
    if version != FORMAT_VERSION:
        raise DecodeError(
            ErrorCode.VersionMismatch,
            f"frame has format version {version}, this peer speaks version {FORMAT_VERSION}",
        )
    return kind


def _kind_name(kind: int) -> str:
    try:
        return Kind(kind).name
    except ValueError:
        return f"unknown kind {kind}"


def decode(
    buf: bytes,
    expected: type[Message] | tuple[type[Message], ...] | None = None,
    max_bytes: int = DEFAULT_MAX_PAYLOAD_BYTES,
) -> Message:
    """Decode one frame.  ``expected`` is the message class (or classes) acceptable here; any other
    kind is ``WrongKind``.  Raises only :class:`DecodeError`."""
    if not isinstance(buf, bytes):
        buf = bytes(buf)
    kind = decode_header(buf, max_bytes)
    if expected is None:
        cls = MESSAGES.get(kind)
        if cls is None:
            raise DecodeError(ErrorCode.WrongKind, f"{_kind_name(kind)} is not an env-server message")
    elif isinstance(expected, tuple):
        cls = next((c for c in expected if c.KIND == kind), None)
        if cls is None:
            want = " or ".join(c.KIND.name for c in expected)
            raise DecodeError(ErrorCode.WrongKind, f"expected {want}, got {_kind_name(kind)}")
    elif expected.KIND == kind:
        cls = expected
    else:
        raise DecodeError(ErrorCode.WrongKind, f"expected {expected.KIND.name}, got {_kind_name(kind)}")
    r = _Reader(buf, HEADER_SIZE)
    msg = cls._read_body(r)
    if r.pos != r.end:
        raise DecodeError(ErrorCode.Malformed, f"{r.end - r.pos} trailing bytes after the {cls.__name__} body")
    return msg

"""Every Zenoh key expression the env server uses, in one place (mirrors proto's key scheme in
proto/WIRE.md: env servers are shared by runs, so their keys carry no run name)."""

from __future__ import annotations

ENV_PREFIX = "autombpo/env"
ENV_ALIVE_PREFIX = "autombpo/alive/env"

OP_MAKE = "make"
OP_RESET = "reset"
OP_STEP = "step"
OP_STEP_MANY = "step_many"
OP_CLOSE = "close"
OP_STATUS = "status"
ENV_OPS = (OP_MAKE, OP_RESET, OP_STEP, OP_STEP_MANY, OP_CLOSE, OP_STATUS)

# Characters with a meaning in key expressions; a server id is one chunk, so none may appear.
_FORBIDDEN_IN_ID = set("/*$?#")


def check_server_id(server_id: str) -> str:
    """Return ``server_id`` if it can be one key-expression chunk, else raise ValueError."""
    if not server_id or _FORBIDDEN_IN_ID & set(server_id) or server_id.strip() != server_id:
        raise ValueError(f"server id {server_id!r} must be non-empty, without spaces at the ends or any of / * $ ? #")
    return server_id


def env_op_key(server_id: str, op: str) -> str:
    """``autombpo/env/<server>/<op>``: the queryable for one operation."""
    if op not in ENV_OPS:
        raise ValueError(f"unknown env-server operation {op!r}")
    return f"{ENV_PREFIX}/{server_id}/{op}"


def env_alive_key(server_id: str) -> str:
    """``autombpo/alive/env/<server>``: the server's liveliness token."""
    return f"{ENV_ALIVE_PREFIX}/{server_id}"


# Matches every env server's liveliness token (for discovery).
ENV_ALIVE_ANY = f"{ENV_ALIVE_PREFIX}/*"

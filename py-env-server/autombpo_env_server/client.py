"""A small Python client of the env server, used by the tests, the benchmark and by anyone who
wants to drive an env server from Python.  (The workers use the Rust client.)"""

from __future__ import annotations

import time

import numpy as np
import zenoh

from . import keys
from .codec import (
    EnvCloseReply,
    EnvCloseRequest,
    EnvMakeReply,
    EnvMakeRequest,
    EnvResetReply,
    EnvResetRequest,
    EnvStatusReply,
    EnvStatusRequest,
    EnvStepManyReply,
    EnvStepManyRequest,
    EnvStepReply,
    EnvStepRequest,
    ErrorReply,
    Message,
    WireError,
    decode,
)


class ServerError(WireError):
    """The server answered with an ErrorReply."""


class NoReply(Exception):
    """No reply before the timeout, or a Zenoh-level error reply."""


class EnvClient:
    """Requests to one env server.  Thread safe as far as Zenoh queriers are."""

    def __init__(self, session: zenoh.Session, server_id: str, timeout: float = 10.0):
        self.server_id = server_id
        # One querier per operation: the route is resolved once, not per request.  No
        # consolidation: there is one reply per query, and consolidation would hold it back
        # until the query is finalised.
        self._queriers = {
            op: session.declare_querier(
                keys.env_op_key(server_id, op),
                timeout=timeout,
                consolidation=zenoh.ConsolidationMode.NONE,
            )
            for op in keys.ENV_OPS
        }

    def call_raw(self, op: str, payload: bytes) -> bytes:
        """Send ``payload`` as is to ``op``; return the reply frame."""
        for reply in self._queriers[op].get(payload=payload):
            ok = reply.ok
            if ok is None:
                raise NoReply(f"{op}: Zenoh error reply: {reply.err.payload.to_bytes()!r}")
            return ok.payload.to_bytes()
        raise NoReply(f"{op}: no reply from env server {self.server_id!r}")

    def call(self, op: str, request: Message, reply_cls: type[Message]) -> Message:
        reply = decode(self.call_raw(op, request.encode()), (reply_cls, ErrorReply))
        if isinstance(reply, ErrorReply):
            raise ServerError(reply.code, reply.message)
        return reply

    def make(self, env: str, seed: int | None = None, client: str = "py-client") -> EnvMakeReply:
        return self.call(keys.OP_MAKE, EnvMakeRequest(client=client, env=env, seed=seed), EnvMakeReply)

    def reset(self, handle: int, seed: int | None = None) -> EnvResetReply:
        return self.call(keys.OP_RESET, EnvResetRequest(handle=handle, seed=seed), EnvResetReply)

    def step(self, handle: int, action: np.ndarray) -> EnvStepReply:
        return self.call(keys.OP_STEP, EnvStepRequest(handle=handle, action=action), EnvStepReply)

    def step_many(self, steps: list[tuple[int, np.ndarray]]) -> list[EnvStepReply | ErrorReply]:
        req = EnvStepManyRequest(steps=[EnvStepRequest(handle=h, action=a) for h, a in steps])
        return self.call(keys.OP_STEP_MANY, req, EnvStepManyReply).results

    def close(self, handle: int) -> EnvCloseReply:
        return self.call(keys.OP_CLOSE, EnvCloseRequest(handle=handle), EnvCloseReply)

    def status(self) -> EnvStatusReply:
        return self.call(keys.OP_STATUS, EnvStatusRequest(), EnvStatusReply)

    def undeclare(self) -> None:
        for q in self._queriers.values():
            q.undeclare()
        self._queriers.clear()


def server_alive(session: zenoh.Session, server_id: str, timeout: float = 1.0) -> bool:
    """Whether the server's liveliness token is visible now."""
    for reply in session.liveliness().get(keys.env_alive_key(server_id), timeout=timeout):
        if reply.ok is not None:
            return True
    return False


def wait_for_server(session: zenoh.Session, server_id: str, timeout: float = 30.0) -> None:
    """Block until the server's liveliness token appears; TimeoutError after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if server_alive(session, server_id, timeout=min(1.0, max(0.1, deadline - time.monotonic()))):
            return
        time.sleep(0.05)
    raise TimeoutError(f"env server {server_id!r} did not appear within {timeout} s")

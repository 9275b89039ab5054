"""The env server: environments behind Zenoh queryables (proto/WIRE.md, kinds 20-31).

:class:`EnvService` is the request logic without any networking (bytes in, bytes out, never
raises), so it can be exercised in-process; :func:`serve` puts it on a Zenoh session.
"""

from __future__ import annotations

import argparse
import itertools
import json
import logging
import os
import resource
import secrets
import signal
import socket
import sys
import threading
from collections.abc import Callable

import numpy as np

from . import keys
from .codec import (
    DEFAULT_MAX_PAYLOAD_BYTES,
    DecodeError,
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
    ErrorCode,
    ErrorReply,
    Message,
    WireError,
    decode,
)
from . import envs
from .envs import PAPER_ENVS, EnvError, ServedEnv, make_env
from .registry import Registry, SpecError
from .shards import Shard, ShardDied, ShardEnv, pin_process, step_item, step_result

log = logging.getLogger("autombpo_env_server")

_LOG_REPR_CHARS = 400

# The sessions a request can come in on: the network one (router or peers) and the router-free
# one of --local-listen.
LINK_NETWORK = "network"
LINK_LOCAL = "local"
LINKS = (LINK_NETWORK, LINK_LOCAL)


class RequestError(WireError):
    """A request that gets an ErrorReply instead of its normal reply."""

    @classmethod
    def of(cls, e: EnvError) -> RequestError:
        """The reply to a request that an env (or its shard) refused."""
        return cls(ErrorCode[e.code], e.message)


def _summary(obj: object) -> str:
    text = repr(obj)
    return text if len(text) <= _LOG_REPR_CHARS else text[:_LOG_REPR_CHARS] + "..."


class EnvService:
    """The environments of one server and the handlers of its six operations.

    With ``procs`` > 1 the envs are spread over this process and ``procs`` − 1 shard processes
    (:mod:`.shards`), each new env going to the one hosting fewest, and a step-many steps each
    process's envs at the same time.  ``cpus`` pins process i (this one is 0) to
    ``cpus[i % len(cpus)]``; pinning this process pins its threads, and any started later.

    Locking: ``_table_lock`` guards the handle tables and the placement counts and is never
    held while an env runs; each env's own ``lock`` (shared by all PyBullet envs of a process,
    and by all envs of a shard) serialises calls on that env, so a step, a reset and a close of
    the same handle arriving on different Zenoh threads cannot interleave, while different
    MuJoCo envs can run at the same time.  A step-many takes its shards' locks in shard order
    before any env lock of this process.
    """

    def __init__(
        self,
        server_id: str,
        max_envs: int = 64,
        max_payload_bytes: int = DEFAULT_MAX_PAYLOAD_BYTES,
        procs: int = 1,
        cpus: list[int] | None = None,
    ):
        if max_envs < 1:
            raise ValueError("max_envs must be at least 1")
        if procs < 1:
            raise ValueError("procs must be at least 1")
        if cpus is not None and not (cpus and set(cpus) <= os.sched_getaffinity(0)):
            raise ValueError(f"cpus {cpus} must be a non-empty subset of this process's CPUs {sorted(os.sched_getaffinity(0))}")
        self._cpus = cpus
        self.server_id = server_id
        self.max_envs = max_envs
        self.max_payload_bytes = max_payload_bytes
        self._table_lock = threading.Lock()
        self._envs: dict[int, ServedEnv] = {}
        self._clients: dict[int, str] = {}
        # Handles of closed envs, so that a late step gets Closed rather than UnknownHandle.
        self._closed: set[int] = set()
        # Makes in progress hold a place, so that concurrent makes cannot exceed max_envs.
        self._reserved = 0
        # A random high half makes handles unique across restarts of a server with the same
        # id: a worker still holding a handle of the previous process gets UnknownHandle
        # instead of silently stepping someone else's env.
        self._handle_base = secrets.randbits(31) << 32
        self._counter = itertools.count(1)
        self._local_open = 0
        # Steps served, by the session they came in on (LINKS); guarded by the table lock.
        self._steps = dict.fromkeys(LINKS, 0)
        self._shards: list[Shard] = []
        try:
            for index in range(1, procs):
                self._shards.append(Shard(index, self._cpu(index)))
        except BaseException:
            self.stop_shards()
            raise
        if cpus is not None:
            pin_process(self._cpu(0))
        # Serialises replacing dead shards, which takes seconds (a process start).
        self._respawn_lock = threading.Lock()
        self.ops: dict[str, tuple[type[Message], Callable[[Message], Message]]] = {
            keys.OP_MAKE: (EnvMakeRequest, self.make),
            keys.OP_RESET: (EnvResetRequest, self.reset),
            keys.OP_STEP: (EnvStepRequest, self.step),
            keys.OP_STEP_MANY: (EnvStepManyRequest, self.step_many),
            keys.OP_CLOSE: (EnvCloseRequest, self.close),
            keys.OP_STATUS: (EnvStatusRequest, self.status),
        }

    # -- bytes in, bytes out -------------------------------------------------------------

    def handle(self, op: str, payload: bytes, link: str = LINK_NETWORK) -> bytes:
        """Answer one request frame with a reply frame (the success reply or an ErrorReply);
        ``link`` is the session it came in on, for the status reply's step counts."""
        req_cls, fn = self.ops[op]
        try:
            req = decode(payload, req_cls, self.max_payload_bytes)
        except DecodeError as e:
            log.warning("%s: rejected %d-byte request (head %s): %s", op, len(payload), payload[:16].hex(), e)
            return ErrorReply(e.code, e.message).encode()
        try:
            reply = fn(req)
            self._count_steps(reply, link)
            return reply.encode()
        except RequestError as e:
            log.warning("%s %s: %s", op, _summary(req), e)
            return ErrorReply(e.code, e.message).encode()
        except Exception as e:
            log.exception("%s %s: internal error", op, _summary(req))
            return ErrorReply(ErrorCode.Internal, f"{type(e).__name__}: {e}").encode()

    def _count_steps(self, reply: Message, link: str) -> None:
        if isinstance(reply, EnvStepReply):
            n = 1
        elif isinstance(reply, EnvStepManyReply):
            n = sum(isinstance(r, EnvStepReply) for r in reply.results)
        else:
            return
        with self._table_lock:
            self._steps[link] += n

    # -- operations ----------------------------------------------------------------------

    def _lookup(self, handle: int) -> ServedEnv:
        with self._table_lock:
            env = self._envs.get(handle)
            if env is not None:
                return env
            if handle in self._closed:
                raise RequestError(ErrorCode.Closed, f"env {handle} was closed")
        raise RequestError(ErrorCode.UnknownHandle, f"no env with handle {handle} on server {self.server_id!r}")

    def _cpu(self, index: int) -> int | None:
        return None if self._cpus is None else self._cpus[index % len(self._cpus)]

    def _replace_dead_shards(self) -> None:
        with self._respawn_lock:
            for i, shard in enumerate(self._shards):
                if shard.dead:
                    shard.stop()
                    self._shards[i] = Shard(shard.index, shard.cpu)
                    log.info("env shard %d restarted (pid %s)", shard.index, self._shards[i].pid)

    def _place(self) -> Shard | None:
        """The process hosting fewest envs (None: this one), its count raised; table lock held."""
        shard = min((s for s in self._shards if not s.dead), key=lambda s: s.envs_open, default=None)
        if shard is None or self._local_open <= shard.envs_open:
            self._local_open += 1
            return None
        shard.envs_open += 1
        return shard

    def _unplace(self, shard: Shard | None) -> None:
        """Undo :meth:`_place`; table lock held."""
        if shard is None:
            self._local_open -= 1
        else:
            shard.envs_open -= 1

    def make(self, req: EnvMakeRequest) -> EnvMakeReply:
        if any(s.dead for s in self._shards):
            try:
                self._replace_dead_shards()
            except Exception:
                log.exception("restarting a dead env shard")
        with self._table_lock:
            if len(self._envs) + self._reserved >= self.max_envs:
                raise RequestError(ErrorCode.Full, f"server {self.server_id!r} already hosts its maximum of {self.max_envs} envs")
            self._reserved += 1
            shard = self._place()
            handle = self._handle_base | next(self._counter)
        made = False
        try:
            try:
                env = make_env(req.env, req.seed) if shard is None else ShardEnv(shard, handle, req.env, req.seed)
            except EnvError as e:
                raise RequestError.of(e) from e
            with self._table_lock:
                self._envs[handle] = env
                self._clients[handle] = req.client
            made = True
        finally:
            with self._table_lock:
                self._reserved -= 1
                if not made:
                    self._unplace(shard)
        where = "" if shard is None else f" in shard {shard.index}"
        log.info("make %s for client %r -> handle %d%s (seed %s, %d open)", req.env, req.client, handle, where, req.seed, len(self._envs))
        return EnvMakeReply(
            handle=handle,
            env=req.env,
            obs_dim=env.obs_dim,
            act_dim=env.act_dim,
            act_low=env.act_low,
            act_high=env.act_high,
            max_episode_steps=env.max_episode_steps,
        )

    def reset(self, req: EnvResetRequest) -> EnvResetReply:
        env = self._lookup(req.handle)
        with env.lock:
            try:
                obs = env.reset(req.seed)
            except EnvError as e:
                raise RequestError.of(e) from e
        return EnvResetReply(handle=req.handle, obs=obs)

    def _step_one(self, req: EnvStepRequest, env: ServedEnv | ShardEnv | None = None) -> EnvStepReply:
        env = env or self._lookup(req.handle)
        with env.lock:
            try:
                obs, reward, terminated, truncated = env.step(req.action)
            except EnvError as e:
                raise RequestError.of(e) from e
        return _step_reply(req.handle, obs, reward, terminated, truncated)

    def step(self, req: EnvStepRequest) -> EnvStepReply:
        return self._step_one(req)

    def step_many(self, req: EnvStepManyRequest) -> EnvStepManyReply:
        """Each shard's items go out first, as one request per shard; this process steps its
        own while the shards step theirs, and then collects their replies."""
        results: list[EnvStepReply | ErrorReply | None] = [None] * len(req.steps)
        local: list[tuple[int, EnvStepRequest, ServedEnv]] = []
        by_shard: dict[int, tuple[Shard, list[tuple[int, EnvStepRequest]]]] = {}
        for i, item in enumerate(req.steps):
            try:
                env = self._lookup(item.handle)
            except RequestError as e:
                results[i] = _item_error(item, e)
                continue
            if isinstance(env, ShardEnv):
                by_shard.setdefault(env.shard.index, (env.shard, []))[1].append((i, item))
            else:
                local.append((i, item, env))
        sent: list[tuple[Shard, list[tuple[int, EnvStepRequest]]]] = []
        try:
            for index in sorted(by_shard):
                shard, items = by_shard[index]
                shard.lock.acquire()
                try:
                    shard.send(("step", [step_item(item.handle, item.action) for _, item in items]))
                except ShardDied as e:
                    shard.lock.release()
                    for i, item in items:
                        results[i] = _item_error(item, RequestError.of(e))
                    continue
                sent.append((shard, items))
            for i, item, env in local:
                try:
                    results[i] = self._step_one(item, env)
                except Exception as e:
                    results[i] = _item_error(item, e)
        finally:
            for shard, items in sent:
                try:
                    replies: list[tuple] = shard.receive()
                except EnvError as e:  # ShardDied included
                    replies = [("err", e.code, e.message)] * len(items)
                finally:
                    shard.lock.release()
                for (i, item), result in zip(items, replies):
                    try:
                        results[i] = _step_reply(item.handle, *step_result(result))
                    except EnvError as e:
                        results[i] = _item_error(item, RequestError.of(e))
        return EnvStepManyReply(results=results)  # type: ignore[arg-type]

    def close(self, req: EnvCloseRequest) -> EnvCloseReply:
        with self._table_lock:
            env = self._envs.pop(req.handle, None)
            if env is None:
                if req.handle in self._closed:
                    # Idempotent, so that a worker may retry a close whose reply it lost.
                    return EnvCloseReply(handle=req.handle)
                raise RequestError(ErrorCode.UnknownHandle, f"no env with handle {req.handle} on server {self.server_id!r}")
            self._closed.add(req.handle)
            client = self._clients.pop(req.handle, "")
            n_open = len(self._envs)
            self._unplace(env.shard if isinstance(env, ShardEnv) else None)
        with env.lock:
            env.close()
        log.info("close %s handle %d of client %r (%d open)", env.name, req.handle, client, n_open)
        return EnvCloseReply(handle=req.handle)

    def status(self, req: EnvStatusRequest) -> EnvStatusReply:
        with self._table_lock:
            n_open = len(self._envs)
            steps = dict(self._steps)
        return EnvStatusReply(
            server=self.server_id,
            envs_open=n_open,
            max_envs=self.max_envs,
            steps_network=steps[LINK_NETWORK],
            steps_local=steps[LINK_LOCAL],
        )

    def close_all(self) -> None:
        with self._table_lock:
            handles = list(self._envs)
        for h in handles:
            try:
                self.close(EnvCloseRequest(handle=h))
            except Exception:
                log.exception("closing env %d at shutdown", h)

    def stop_shards(self) -> None:
        for shard in self._shards:
            shard.stop()

    def shutdown(self) -> None:
        """Close every env and stop the shard processes."""
        self.close_all()
        self.stop_shards()

    @property
    def envs_open(self) -> int:
        with self._table_lock:
            return len(self._envs)


# -- Zenoh ---------------------------------------------------------------------------------


def local_config(listen: list[str]):
    """The local listener's session: a peer that only listens (no router, no scouting, no gossip),
    so only the processes of this host that can reach its endpoints see it."""
    conf = zenoh_config("peer", listen, [], scouting=False)
    conf.insert_json5("scouting/gossip/enabled", "false")
    return conf


def zenoh_config(mode: str | None, listen: list[str], connect: list[str], scouting: bool, config_file: str | None = None):
    """A Zenoh config for the server and for test/bench clients: the config file's (if any),
    with what the flags gave over it.  Without a file the mode is peer and multicast scouting
    is off unless asked for (on a shared cluster network it would join unrelated sessions);
    with one, its mode and scouting stand unless a flag is given."""
    import zenoh

    conf = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    if mode is not None or not config_file:
        conf.insert_json5("mode", json.dumps(mode or "peer"))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    if scouting or not config_file:
        conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(scouting)))
    return conf


def _step_reply(handle: int, obs: np.ndarray, reward: float, terminated: bool, truncated: bool) -> EnvStepReply:
    return EnvStepReply(handle=handle, obs=obs, reward=float(np.float32(reward)), terminated=terminated, truncated=truncated)


def _item_error(item: EnvStepRequest, e: Exception) -> ErrorReply:
    """A step-many item's ErrorReply, logged like a whole request's."""
    if isinstance(e, RequestError):
        log.warning("step_many item %s: %s", _summary(item), e)
        return ErrorReply(e.code, e.message)
    log.error("step_many item %s: internal error", _summary(item), exc_info=e)
    return ErrorReply(ErrorCode.Internal, f"{type(e).__name__}: {e}")


class ZenohEnvServer:
    """An :class:`EnvService` declared on a Zenoh session: six queryables and a liveliness token."""

    def __init__(self, session, service: EnvService, owns_service: bool = True, where: str = "", link: str = LINK_NETWORK):
        self.session = session
        self.where = where
        self.link = link
        self.service = service
        # A second declaration of the same service (the local listener) leaves its shutdown
        # to the first.
        self.owns_service = owns_service
        self._queryables = []
        self._token = None

    def _callback(self, op: str):
        # Replies go on the queryable's own key, which is concrete and always intersects the
        # query's; a query's key may be a wildcard (e.g. discovering servers via status).
        reply_key = keys.env_op_key(self.service.server_id, op)
        handle = self.service.handle
        link = self.link

        def on_query(query) -> None:
            # `with query` finalises the query even if replying fails, so the caller is never
            # left waiting for its timeout.
            with query:
                payload = query.payload
                frame = handle(op, payload.to_bytes() if payload is not None else b"", link)
                try:
                    query.reply(reply_key, frame)
                except Exception as e:  # the querier may have gone away; nothing to answer
                    log.warning("%s: could not send reply: %s", op, e)

        return on_query

    def start(self) -> None:
        sid = self.service.server_id
        for op in keys.ENV_OPS:
            self._queryables.append(self.session.declare_queryable(keys.env_op_key(sid, op), self._callback(op)))
        # The token comes last: whoever sees it can already query every operation.
        self._token = self.session.liveliness().declare_token(keys.env_alive_key(sid))
        log.info(
            "env server %r serving %s/%s/{%s} (max %d envs)%s",
            sid,
            keys.ENV_PREFIX,
            sid,
            ",".join(keys.ENV_OPS),
            self.service.max_envs,
            self.where,
        )

    def stop(self) -> None:
        # Token first, so that clients stop choosing this server before it stops answering.
        if self._token is not None:
            self._token.undeclare()
            self._token = None
        for q in self._queryables:
            q.undeclare()
        self._queryables.clear()
        if self.owns_service:
            self.service.shutdown()


def default_server_id() -> str:
    host = "".join(c if c.isalnum() or c in "-_." else "-" for c in socket.gethostname()) or "host"
    return f"{host}-{os.getpid()}"


def _cpu_list(text: str) -> list[int]:
    return [int(c) for c in text.split(",")]


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="autombpo-env-server",
        description="Serve gymnasium MuJoCo and PyBullet environments to AutoMBPO workers over Zenoh.",
    )
    p.add_argument("--listen", nargs="+", action="extend", default=[], metavar="ENDPOINT", help="Zenoh endpoints to listen on, e.g. tcp/0.0.0.0:7447")
    p.add_argument("--connect", nargs="+", action="extend", default=[], metavar="ENDPOINT", help="Zenoh endpoints (routers or peers) to connect to")
    p.add_argument("--mode", choices=["peer", "client", "router"], default=None, help="Zenoh session mode (default: the config file's, else peer)")
    p.add_argument(
        "--local-listen",
        nargs="+",
        action="extend",
        default=[],
        metavar="ENDPOINT",
        help="also serve on these endpoints of this host (loopback or unix socket) through a second, "
        "router-free session, for workers beside this server (their --local-env): their steps never "
        "cross the router",
    )
    p.add_argument("--id", dest="server_id", default=None, help="server id in the key expressions (default <host>-<pid>)")
    p.add_argument("--max-envs", type=int, default=64, help="most envs hosted at once (default 64)")
    p.add_argument(
        "--procs",
        type=int,
        default=1,
        help="processes the envs are spread over, this one included; a step-many steps each process's envs in parallel (default 1)",
    )
    p.add_argument(
        "--cpus",
        type=_cpu_list,
        default=None,
        metavar="LIST",
        help="pin process i of --procs (this one is 0) to the i-th CPU of this comma-separated list, cycling (default: no pinning)",
    )
    p.add_argument(
        "--register",
        action="append",
        default=[],
        metavar="[NAME=]TARGET",
        help="serve one more env under NAME (repeatable): TARGET is module.path:EnvClass (a gymnasium entry point), "
        "module.path:make_env (a factory returning a gymnasium.Env), module.path:Env-v0 (an id the module registers "
        "with gymnasium) or Env-v0 (a registered id); NAME defaults to the class, factory or id. Only this command "
        "line adds envs: a make request never imports anything. See docs/YOUR_ENV.md",
    )
    p.add_argument("--scouting", action="store_true", help="enable Zenoh multicast scouting (off by default)")
    p.add_argument("--max-payload-bytes", type=int, default=DEFAULT_MAX_PAYLOAD_BYTES, help="largest request frame accepted (default 16 MiB)")
    p.add_argument(
        "--config",
        default=os.environ.get("ZENOH_CONFIG") or None,
        metavar="FILE",
        help="Zenoh JSON5 config file to start from (default: $ZENOH_CONFIG, Zenoh's own variable); the flags above override it",
    )
    p.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"], help="log level (default INFO)")
    args = p.parse_args(argv)
    if args.server_id is None:
        args.server_id = default_server_id()
    try:
        keys.check_server_id(args.server_id)
    except ValueError as e:
        p.error(str(e))
    if args.max_envs < 1:
        p.error("--max-envs must be at least 1")
    if args.procs < 1:
        p.error("--procs must be at least 1")
    if args.cpus is not None and not set(args.cpus) <= os.sched_getaffinity(0):
        p.error(f"--cpus must name CPUs this process may run on: {sorted(os.sched_getaffinity(0))}")
    if args.max_payload_bytes < 4:
        p.error("--max-payload-bytes must be at least 4")
    return args


def load_registry(specs: list[str]) -> Registry:
    """The ``--register`` envs, installed for this process (and the shards it starts); raises
    :class:`SpecError` for a malformed or duplicate argument, and keeps import failures inside."""
    registry = Registry(specs, reserved=frozenset(PAPER_ENVS))
    envs.set_registry(registry)
    return registry


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    try:
        load_registry(args.register)
    except SpecError as e:
        log.error("%s", e)
        return 2
    import zenoh

    zenoh.init_log_from_env_or("error")
    stop = threading.Event()

    def on_signal(signum, _frame):
        log.info("received %s, shutting down", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)

    # The shard processes start before the Zenoh session opens, and get none of its state.
    service = EnvService(args.server_id, args.max_envs, args.max_payload_bytes, args.procs, args.cpus)
    try:
        session = zenoh.open(zenoh_config(args.mode, args.listen, args.connect, args.scouting, args.config))
    except BaseException:
        service.stop_shards()
        raise
    servers = [ZenohEnvServer(session, service)]
    local_session = None
    try:
        if args.local_listen:
            local_session = zenoh.open(local_config(args.local_listen))
            where = f" on this host's {', '.join(args.local_listen)}"
            servers.append(ZenohEnvServer(local_session, service, owns_service=False, where=where, link=LINK_LOCAL))
        for server in servers:
            server.start()
        while not stop.wait(1.0):
            pass
    finally:
        for server in reversed(servers):
            server.stop()
        if local_session is not None:
            local_session.close()
        session.close()
    # The same footprint line as the Rust binaries' (deploy/README.md's sizing table); the
    # shard processes count on their own.
    usage = resource.getrusage(resource.RUSAGE_SELF)
    log.info(
        "env server %r stopped cpu_secs=%.2f peak_rss_mib=%.1f",
        args.server_id,
        usage.ru_utime + usage.ru_stime,
        usage.ru_maxrss / 1024,
    )
    return 0

"""The bus: the only module that imports zenoh.

Services are queryables whose handlers run on a worker pool and reply from there
(deferred replies: the Query is kept and finalised with ``with query:``). Every
handler error becomes a ``reply_err`` with ``{code, message}``: an exception that
escaped a zenoh callback would make the client's ``get`` return nothing at all.
"""

from __future__ import annotations

import json
import logging
import threading
import time
import traceback
from concurrent.futures import ThreadPoolExecutor
from typing import Callable

import zenoh

from . import codec, handoff, heap
from .errors import Internal, MotiondError, StartError
from .keys import valid_name

log = logging.getLogger("motiond.bus")
MSGPACK = zenoh.Encoding("application/msgpack")
JSON = zenoh.Encoding("application/json")
#: how long a peer that stopped answering (kill -9, a cable pulled) stays in the fleet [ms]; Zenoh's default is 10 s
LEASE_MS = 3000
TRIM_AFTER_S = 0.2    # a request that ran longer gives its freed heap back (daemon/heap.py)

Handler = Callable[[bytes, str], bytes]


def client_config(connect: list[str], mode: str = "client") -> "zenoh.Config":
    """A Zenoh config for a client of the daemon: explicit endpoints, no scouting."""
    return zenoh.Config.from_json5(json.dumps({
        "mode": mode,
        "connect": {"endpoints": list(connect)},
        "listen": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        # zenoh maps a 16 MiB shared-memory pool per peer that ever sent ≥ 8 KB and keeps it after the peer's
        # session closes (+16 MB RSS per CLI call with a big demo); loopback TCP is fast enough
        "transport": {"shared_memory": {"enabled": False}},
    }))


def client_config_from(path, connect: list[str]) -> "zenoh.Config":
    """A client's Zenoh config from a json5 file (credentials, TLS, ...), with ``connect`` endpoints."""
    conf = zenoh.Config.from_file(str(path))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return conf


def router_config(listen: list[str], connect: list[str] = (), path=None) -> "zenoh.Config":
    """A plain Zenoh router (``motiond router``): explicit endpoints, no scouting, unless a file says more.
    A file's ``mode`` is overridden: the ACL recipe of docs/recipes/ serves a peer daemon and a router alike."""
    if path is not None:
        conf = zenoh.Config.from_file(str(path))
        conf.insert_json5("mode", '"router"')
        if listen:
            conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
        if connect:
            conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
        return conf
    return zenoh.Config.from_json5(json.dumps({
        "mode": "router", "listen": {"endpoints": list(listen)}, "connect": {"endpoints": list(connect)},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"shared_memory": {"enabled": False}, "link": {"tx": {"lease": LEASE_MS}}},
    }))


def open_router(conf: "zenoh.Config"):
    """Open a router session (the Python binding runs a full router; ``zenohd`` is not on the registries)."""
    try:
        return zenoh.open(conf)
    except Exception as e:  # noqa: BLE001 - one line, not a Rust source path
        text = str(e).split(" at /")[0].strip().splitlines()[0] if str(e) else type(e).__name__
        raise StartError(f"zenoh could not open the router: {text} (is the endpoint already in use?)") from None


def daemon_config(cfg) -> "zenoh.Config":
    if cfg.zenoh_config is not None:
        conf = zenoh.Config.from_file(str(cfg.zenoh_config))
        if cfg.listen is not None:
            conf.insert_json5("listen/endpoints", json.dumps(cfg.listen))
        if cfg.connect:
            conf.insert_json5("connect/endpoints", json.dumps(cfg.connect))
        return conf
    return zenoh.Config.from_json5(cfg.zenoh_json())


def key_matches(declared: str, key: str) -> bool:
    """Whether ``key`` is exactly the service key ``declared``; a ``*`` chunk of ``declared`` stands for one
    name chunk (letters, digits, '_', '-', '.'), never for a wildcard."""
    if "*" not in declared:
        return key == declared
    want, got = declared.split("/"), key.split("/")
    return len(want) == len(got) and all(w == g or (w == "*" and valid_name(g)) for w, g in zip(want, got))


#: the long pool's slots (running + queued) one service may hold; the teaching pool's slots
LONG_SHARE = 0.5
TEACH_SLOTS = 6

#: a query without ``?timeout=`` is taken to wait Zenoh's default query timeout (10 s)
DEFAULT_QUERY_TIMEOUT = 10.0


def _client_timeout(query) -> float:
    """How long the querier waits: its selector's ``timeout`` parameter [s] (0.05 … 3600), else Zenoh's default."""
    try:
        value = query.parameters.get("timeout")
        t = float(value) if value is not None else DEFAULT_QUERY_TIMEOUT
    except (TypeError, ValueError, AttributeError):
        return DEFAULT_QUERY_TIMEOUT
    return min(max(t, 0.05), 3600.0) if t == t else DEFAULT_QUERY_TIMEOUT


def _json_encoding(query) -> bool:
    """Whether a query says it is JSON (``application/json``, ``text/json``)."""
    return str(query.encoding).startswith(("application/json", "text/json"))


class Shares:
    """How many slots of a pool each service holds (running or queued), for a per-service share of it."""

    def __init__(self):
        self._held: dict[str, int] = {}
        self._lock = threading.Lock()

    def take(self, key: str, limit: int) -> bool | None:
        """True, or None when ``key`` holds ``limit`` slots already; release with :meth:`give`."""
        with self._lock:
            held = self._held.get(key, 0)
            if held >= limit:
                return None
            self._held[key] = held + 1
            return True

    def give(self, key: str) -> None:
        with self._lock:
            self._held[key] = max(0, self._held.get(key, 0) - 1)

    def take_all(self, claims) -> str | None:
        """Take a slot of each ``(key, limit, refusal)`` claim in turn; the refusal of the first one full (the
        ones taken before it given back), or None."""
        for i, (key, limit, refusal) in enumerate(claims):
            if self.take(key, limit) is None:
                self.give_all(claims[:i])
                return refusal
        return None

    def give_all(self, claims) -> None:
        for key, _, _ in claims:
            self.give(key)


class OtherProtocols:
    """What a driver needs of the bus to speak another protocol on it (ROS 2 over rmw_zenoh): raw samples with
    attachments, raw queries, and the graph's liveliness tokens. Mixed into :class:`Bus` (its session, lock,
    publishers and entities)."""

    def publish_raw(self, key: str, payload: bytes, attachment: bytes | None = None) -> None:
        """Publish bytes that are not motiond's msgpack (another protocol's wire format, e.g. ROS 2's CDR over
        rmw_zenoh), with an optional attachment."""
        with self._lock:
            pub = self._publishers.get(key)
            if pub is None:
                pub = self._publishers[key] = self.session.declare_publisher(key)
        if attachment is None:
            pub.put(payload)
        else:
            pub.put(payload, attachment=attachment)

    def subscribe_raw(self, key: str, callback: Callable[[bytes, str, bytes | None], None]):
        """``callback(payload, key, attachment or None)`` per sample, in Zenoh's receiving thread (keep it short)."""
        def on_sample(sample):
            try:
                att = sample.attachment
                callback(sample.payload.to_bytes(), str(sample.key_expr), None if att is None else att.to_bytes())
            except Exception:  # noqa: BLE001
                log.error("error in subscriber %s:\n%s", key, traceback.format_exc())
        try:
            handler = zenoh.handlers.Callback(on_sample, indirect=False)
        except (AttributeError, TypeError):
            handler = on_sample
        sub = self.session.declare_subscriber(key, handler)
        self._entities.append(sub)
        return sub

    def query_raw(self, key: str, payload: bytes, attachment: bytes | None,
                  callback: Callable[[bool, bytes, bytes | None], None], timeout: float) -> None:
        """Query ``key`` in another protocol's format (a ROS 2 service over rmw_zenoh: every complete
        queryable, latest consolidation, as rmw_zenoh's clients do) without waiting: ``callback(ok, payload,
        attachment)`` per reply, in Zenoh's thread (keep it short); no reply within ``timeout`` is no call."""
        def on_reply(reply):
            try:
                r = reply.ok if reply.ok is not None else reply.err
                ok = reply.ok is not None
                att = getattr(r, "attachment", None)
                callback(ok, r.payload.to_bytes(), None if att is None else att.to_bytes())
            except Exception:  # noqa: BLE001
                log.error("error in the reply handler of %s:\n%s", key, traceback.format_exc())
        self.session.get(key, on_reply, payload=payload, attachment=attachment, timeout=timeout,
                         target=zenoh.QueryTarget.ALL_COMPLETE, consolidation=zenoh.ConsolidationMode.LATEST)

    def token(self, key: str):
        tok = self.session.liveliness().declare_token(key)
        self._entities.append(tok)
        return tok

    def alive(self, key: str, timeout: float = 2.0) -> list[str]:
        return [str(r.ok.key_expr) for r in self.session.liveliness().get(key, timeout=timeout) if r.ok is not None]

    def watch_alive(self, key: str, callback: Callable[[str, bool], None]) -> None:
        """``callback(token_key, alive)`` whenever a liveliness token matching ``key`` appears or goes."""
        def on_sample(sample):
            try:
                callback(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
            except Exception:  # noqa: BLE001 - never let an exception into zenoh's thread
                log.exception("liveliness watcher of %s failed", key)
        self._entities.append(self.session.liveliness().declare_subscriber(key, on_sample))


class Bus(OtherProtocols):
    def __init__(self, conf: "zenoh.Config", workers: int = 4, light_workers: int = 2, long_workers: int = 2,
                 long_queue: int = 8):
        try:
            self._listen = json.loads(conf.get_json("listen/endpoints") or "[]")
        except Exception:  # noqa: BLE001 - a config without listen endpoints
            self._listen = []
        try:       # the access-control section, for the roles' fair shares (daemon/roles.py)
            self.acl = json.loads(conf.get_json("access_control") or "null")
        except Exception:  # noqa: BLE001 - a config without one
            self.acl = None
        try:
            self.session = zenoh.open(conf)
        except Exception as e:  # noqa: BLE001 - zenoh.ZError: one line for the user, not a Rust source path
            text = str(e).split(" at /")[0].strip().splitlines()[0] if str(e) else type(e).__name__
            listening = bool(self._listen)
            raise StartError(f"zenoh could not open a session: {text}" + (
                " (is the endpoint already in use by another motiond?)" if listening else
                " (is a daemon running there? start one with: motiond run)")) from None
        self._pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="motiond-svc")
        # cheap services (info, list, get, describe, cancel) have threads of their own: heavy plans never queue them
        self._light = ThreadPoolExecutor(max_workers=light_workers, thread_name_prefix="motiond-light")
        # long work (refine, learn, ik, recognize, smoothing a recording) has its own few threads and a bounded
        # queue: four refines cannot hold every worker, so plan, check, scene and execute keep being answered
        self._long = ThreadPoolExecutor(max_workers=long_workers, thread_name_prefix="motiond-long")
        self._long_slots = threading.BoundedSemaphore(long_workers + long_queue)
        self._long_limit = long_workers + long_queue
        # teaching (learn, a recording's stop, a library's update) has a thread and a queue of its own: ten
        # viewers' ik requests filling the long pool refused the operator's learn and record/stop at once
        self._teach = ThreadPoolExecutor(max_workers=1, thread_name_prefix="motiond-teach")
        self._teach_slots = threading.BoundedSemaphore(TEACH_SLOTS)
        # and in the long pool one service holds at most its share of the slots: ik cannot keep refine out
        self._shares = Shares()
        # a restricted role's services (a viewer's plan, check) have threads of their own: daemon/roles.py
        self._role_pools: dict[str, ThreadPoolExecutor] = {}
        self._entities: list = []
        self._publishers: dict[str, object] = {}
        self.mirror: Callable[[str], str | None] | None = None   # key -> its JSON copy's key, or None
        self._lock = threading.Lock()
        self._closed = False

    @classmethod
    def for_daemon(cls, cfg) -> "Bus":
        bus = cls(daemon_config(cfg), workers=cfg.workers)
        bus.max_payload = cfg.max_payload
        return bus

    @classmethod
    def for_client(cls, connect: list[str], zenoh_config=None) -> "Bus":
        conf = client_config(connect) if zenoh_config is None else client_config_from(zenoh_config, connect)
        return cls(conf, workers=1)

    # ---- serving ----
    max_payload: int = 64 * 1024 * 1024

    @property
    def long_slots(self) -> int:
        return self._long_limit

    def _pools(self) -> list[ThreadPoolExecutor]:
        return [self._pool, self._light, self._long, self._teach, *self._role_pools.values()]

    def _role_pool(self, role) -> ThreadPoolExecutor:
        with self._lock:
            pool = self._role_pools.get(role.name)
            if pool is None:
                pool = self._role_pools[role.name] = ThreadPoolExecutor(max_workers=role.workers,
                                                                        thread_name_prefix=role.pool_name())
            return pool

    def serve(self, key: str, handler: Handler, light: bool = False, long: bool | str = False,
              max_payload: int | None = None, role=None) -> None:
        """Declare a queryable on ``key``; ``handler(payload, key) -> reply bytes``.

        Only a query on exactly ``key`` runs the handler: a wildcard query (``motiond/**``) reaches every
        queryable it intersects, with the same payload, and gets a ``bad_request`` from each instead.
        ``max_payload``: this service's own limit (below the daemon's), for requests that hold no bulk data.
        ``long``: True (the long pool, where one service may hold at most LONG_SHARE of the slots) or "teach"
        (a thread and queue of its own).
        ``role``: the narrowest restricted role that may call this service (a :class:`daemon.roles.Role`): its
        work runs on that role's threads, and long work holds one of that role's long slots too."""
        teach = long == "teach"
        pool = (self._light if light else self._teach if teach else self._long if long else
                self._role_pool(role) if role is not None else self._pool)
        slots = self._teach_slots if teach else self._long_slots
        limit = TEACH_SLOTS if teach else self._long_limit
        share = limit if teach else max(1, int(LONG_SHARE * self._long_limit))
        own = max_payload
        # the shares a long request holds while it runs or queues: its service's, and its role's
        claims = [(key, share, f"busy: {key} holds its share of the long-request slots, {share} of {limit} running "
                               "or queued; the others stay free for the rest; try again when one has finished")]
        if role is not None and not teach:
            claims.append((f"role {role.name}", role.long, (
                f"busy: the long services the role {role.name!r} may call hold its share of the long-request "
                f"slots, {role.long} of {limit} running or queued ([limits.{role.key}] long = {role.long}); "
                "the rest stay free for the services only other roles may call; try again when one has finished")))
        claims = claims if long else []

        def on_query(query):
            concrete = str(query.key_expr)
            as_json = _json_encoding(query)            # every refusal in the request's own encoding
            if not key_matches(key, concrete):
                with query:
                    Bus._reply_err(query, codec.pack({"code": "bad_request", "message":
                                   f"key: {concrete[:200]!r} is not the exact key of a service; services "
                                   f"answer only their exact key (this one: {key})"}), as_json)
                return
            size = len(query.payload) if query.payload is not None else 0
            if size > self.max_payload:       # refused before the payload is copied out of zenoh
                with query:
                    Bus._reply_err(query, codec.pack({"code": "too_large", "message": f"payload is {size} bytes, the "
                                   f"limit is {self.max_payload} (config max_payload)"}), as_json)
                return
            if own is not None and size > own:  # a request of ids and small fields: never worth decoding
                with query:
                    Bus._reply_err(query, codec.pack({"code": "too_large", "message": f"payload is {size} bytes; "
                                   f"{key} takes at most {own} (its request holds no bulk data)"}), as_json)
                return
            deadline = time.monotonic() + _client_timeout(query)
            refused = self._shares.take_all(claims)
            if refused is not None:
                with query:
                    Bus._reply_err(query, codec.pack({"code": "conflict", "message": refused}), as_json)
                return
            if long and not slots.acquire(blocking=False):
                self._shares.give_all(claims)
                what = ("teaching requests (learn, record/stop, models/update)" if teach else
                        "long requests (refine, ik, recognize)")
                with query:
                    Bus._reply_err(query, codec.pack({"code": "conflict", "message": (
                        f"busy: {limit} {what} are running or queued; try again when one has finished")}), as_json)
                return

            def done(_f):
                slots.release()
                self._shares.give_all(claims)
            try:
                fut = pool.submit(self._answer, query, handler, deadline)
                if long:
                    fut.add_done_callback(done)
            except RuntimeError:  # pool shut down: we are stopping
                if long:
                    done(None)
                with query:
                    Bus._reply_err(query, codec.pack({"code": "conflict", "message": "daemon is stopping"}), as_json)
        self._entities.append(self.session.declare_queryable(key, on_query))

    @staticmethod
    def _answer(query, handler: Handler, deadline: float = float("inf")) -> None:
        """Run the handler and reply. A request sent with encoding ``application/json`` (or whose payload is a
        JSON object) is answered in JSON, typed arrays as nested lists: curl-like tools and languages without
        msgpack work too. A request whose client has given up (its deadline passed while it queued) is not
        started: an execute nobody waits for must not move the robot."""
        t0 = time.monotonic()
        try:
            with handoff.serving():                      # background work waits for its end
                Bus._answer_query(query, handler, deadline)
        finally:
            codec.forget()                                # the arrays its payload's check built (codec._kept)
            handoff.settle()                              # what a module it imported made: out of the collector
            if time.monotonic() - t0 > TRIM_AFTER_S:      # a long request's temporaries: back to the system
                heap.trim()

    @staticmethod
    def _answer_query(query, handler: Handler, deadline: float) -> None:
        with query:
            key = str(query.key_expr)
            as_json = False
            late = time.monotonic() - deadline
            if late > 0:
                log.warning("%s not started: its client's timeout passed %.1f s ago while it queued", key, late)
                Bus._reply_err(query, codec.pack({"code": "conflict", "message": (
                    f"not started: the request queued past its client's timeout ({late:.1f} s ago; the daemon was "
                    "busy); send it again, or with a longer timeout (selector parameter ?timeout=<s>)")}),
                    _json_encoding(query))
                return
            try:
                payload = query.payload.to_bytes() if query.payload is not None else b""
                as_json = _json_encoding(query) or payload.lstrip()[:1] == b"{"
                with handoff.collector_paused(len(payload) >= handoff.BIG_PAYLOAD):
                    if as_json:
                        payload = codec.json_to_msgpack(payload)
                    out = handler(payload, key)
            except MotiondError as e:
                Bus._reply_err(query, codec.pack(e.to_wire()), as_json)
                return
            except Exception as e:  # noqa: BLE001 - the daemon must keep serving
                log.error("internal error serving %s:\n%s", key, traceback.format_exc())
                err = Internal(f"{type(e).__name__}: {e} (see the daemon log)")
                Bus._reply_err(query, codec.pack(err.to_wire()), as_json)
                return
            if as_json:
                query.reply(query.key_expr, codec.msgpack_to_json(out), encoding=JSON)
            else:
                query.reply(query.key_expr, out, encoding=MSGPACK)

    @staticmethod
    def _reply_err(query, packed: bytes, as_json: bool) -> None:
        if as_json:
            query.reply_err(codec.msgpack_to_json(packed), encoding=JSON)
        else:
            query.reply_err(packed, encoding=MSGPACK)

    # ---- pub/sub and liveliness ----
    def publish(self, key: str, payload: bytes) -> None:
        with self._lock:
            pub = self._publishers.get(key)
            if pub is None:
                pub = self._publishers[key] = self.session.declare_publisher(key, encoding=MSGPACK)
        pub.put(payload)
        json_key = self.mirror(key) if self.mirror is not None else None
        if json_key is not None:             # the topic's JSON copy, for clients without msgpack (config json_topics)
            with self._lock:
                jpub = self._publishers.get(json_key)
                if jpub is None:
                    jpub = self._publishers[json_key] = self.session.declare_publisher(json_key, encoding=JSON)
            jpub.put(codec.msgpack_to_json(payload))

    def zid(self) -> str:
        """This session's Zenoh id, as hex."""
        return str(self.session.info.zid())

    def forget(self, key: str) -> None:
        """Undeclare the publisher of ``key`` (keys used once, e.g. an execution's progress) and of its JSON copy."""
        json_key = self.mirror(key) if self.mirror is not None else None
        if json_key is not None:
            self.forget_one(json_key)
        self.forget_one(key)

    def forget_one(self, key: str) -> None:
        with self._lock:
            pub = self._publishers.pop(key, None)
        if pub is not None:
            try:
                pub.undeclare()
            except Exception:  # noqa: BLE001 - already gone
                pass

    def subscribe(self, key: str, callback: Callable[[bytes, str], None], remote_only: bool = False,
                  direct: bool = False):
        """``callback(payload, key)`` per sample; ``remote_only``: not the samples this session publishes;
        ``direct``: run a short callback in Zenoh's receiving thread (a Python callback otherwise costs a thread
        per subscription: 1,000 recordings were 1,000 threads)."""
        def on_sample(sample):
            try:
                callback(sample.payload.to_bytes(), str(sample.key_expr))
            except Exception:  # noqa: BLE001
                log.error("error in subscriber %s:\n%s", key, traceback.format_exc())
        handler = on_sample
        if direct:
            try:
                handler = zenoh.handlers.Callback(on_sample, indirect=False)
            except (AttributeError, TypeError):     # a binding without the (unstable) option: a thread it is
                handler = on_sample
        sub = (self.session.declare_subscriber(key, handler, allowed_origin=zenoh.Locality.REMOTE) if remote_only
               else self.session.declare_subscriber(key, handler))
        self._entities.append(sub)
        return sub

    def unsubscribe(self, sub) -> None:
        if sub in self._entities:
            self._entities.remove(sub)
        sub.undeclare()

    def locators(self) -> list[str]:
        """The endpoints this session listens on (for the startup line)."""
        eps = self._listen
        if isinstance(eps, dict):          # per-mode endpoints {peer: [...], router: [...]}
            eps = [e for v in eps.values() for e in (v or [])]
        return [str(e) for e in eps or []]

    # ---- querying ----
    def get(self, key: str, payload: bytes = b"", timeout: float = 10.0, json: bool = False) -> list[tuple[bool, bytes]]:
        """Query ``key``; a list of ``(ok, payload)`` (empty when nobody serves the key). The selector carries
        ``?timeout=<s>``: the daemon does not start work this call has stopped waiting for."""
        out = []
        selector = zenoh.Selector(key, f"timeout={timeout:g}")
        for r in self.session.get(selector, payload=payload, encoding=JSON if json else MSGPACK, timeout=timeout):
            if r.ok is not None:
                out.append((True, r.ok.payload.to_bytes()))
            else:
                out.append((False, r.err.payload.to_bytes()))
        return out

    # ---- shutdown ----
    def close(self, drain: float = 0.5) -> None:
        """Undeclare everything and close the session (else the interpreter hangs at exit)."""
        if self._closed:
            return
        self._closed = True
        for ent in reversed(self._entities):
            try:
                ent.undeclare()
            except Exception:  # noqa: BLE001 - already gone
                pass
        # answers in flight still go out, for at most ``drain`` seconds: queued work is cancelled, and long work
        # (a refine checks the daemon's stop flag) ends early, so a stop never waits for a request to finish
        deadline = time.monotonic() + drain
        for pool in self._pools():
            pool.shutdown(wait=False, cancel_futures=True)
        for pool in self._pools():
            for th in list(getattr(pool, "_threads", ())):
                th.join(timeout=max(0.0, deadline - time.monotonic()))
        for pub in self._publishers.values():
            try:
                pub.undeclare()
            except Exception:  # noqa: BLE001
                pass
        self.session.close()

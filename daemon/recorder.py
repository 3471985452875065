"""Recording: samples are written to the store as they arrive (every 50 ms), so a
``kill -9`` loses at most the last ~50 ms; a restarted daemon turns a recording it
finds open into a demo marked ``incomplete``."""

from __future__ import annotations

import logging
import threading
import time

import numpy as np

from . import codec, smoothing
from .codec import as_array
from .errors import BadRequest, Conflict, Internal, NotFound
from .learning import Demo
from .store import new_secret, public

log = logging.getLogger("motiond.recorder")
FLUSH_S = 0.05


#: open recording sessions at most (each holds a subscription and a buffer until record/stop or cancel)
MAX_RECORDINGS = 64
#: a recording that received nothing for this long is ended: kept as an incomplete demo if it holds
#: samples (event ``recording_expired``), else dropped
RECORDING_IDLE_S = 3600.0


class Session:
    def __init__(self, sid: str, robot: str, input_name: str, inp, meta: dict):
        self.id, self.robot, self.input_name, self.input, self.meta = sid, robot, input_name, inp, meta
        self.buffer: list = []
        self.seq = 0
        self.received = 0
        self.rejected = 0
        self.last_error = None
        self.lock = threading.Lock()
        self.flush_lock = threading.Lock()   # one flush at a time: a swap and its write are one step
        self.closed = False
        self.sub = None
        self.last = time.monotonic()         # of the last sample (or the start): idle recordings expire


class Recorder:
    def __init__(self, daemon):
        self.d = daemon
        self.sessions: dict[str, Session] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._flush_loop, name="motiond-recorder", daemon=True)

    def start(self) -> None:
        self.recover()
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        for s in list(self.sessions.values()):
            self._flush(s)

    # ---- persistence ----
    def _flush_loop(self) -> None:
        while not self._stop.wait(FLUSH_S):
            now = time.monotonic()
            for s in list(self.sessions.values()):
                try:
                    self._flush(s)
                    if now - s.last > RECORDING_IDLE_S:
                        self._expire(s.id)
                except Exception:  # noqa: BLE001 - keep recording the others
                    log.exception("flushing recording %s", public(s.id))

    def _expire(self, sid: str) -> None:
        """End a recording nobody fed for RECORDING_IDLE_S: what it holds becomes an incomplete demo."""
        try:
            s = self._take(sid)
        except NotFound:
            return                           # stopped meanwhile
        demo_id = None
        try:
            samples = self.d.store.recording_samples(s.id)
            if len(samples) >= 2:
                demo_id = self._save(s.input, samples, s.meta, smoothing.options("none"), incomplete=True)
        except BadRequest:                   # fewer than 2 usable samples: nothing a demo could be made of
            pass
        finally:
            self.d.store.end_recording(s.id)
        log.warning("recording %s… idle for %.0f s: ended (%s)", public(s.id), RECORDING_IDLE_S,
                    f"kept as incomplete demo {demo_id}" if demo_id else "it held no demo")
        self.d.emit("recording_expired", session=public(s.id), demo=demo_id)

    def _flush(self, s: Session) -> None:
        with s.flush_lock:
            with s.lock:
                batch, s.buffer = s.buffer, []
                first = s.seq
                s.seq += len(batch)
            if batch:
                try:
                    self.d.store.append_samples(s.id, first, batch)
                except Exception:
                    with s.lock:           # put them back: the next flush retries, nothing is lost
                        s.buffer[:0] = batch
                        s.seq -= len(batch)
                    raise

    def recover(self) -> None:
        """Open recordings left by a crash become demos marked incomplete."""
        for sid, meta in self.d.store.open_recordings():
            try:
                samples = self.d.store.recording_samples(sid)
                if len(samples) >= 2:
                    inp = self._input(meta["input"], meta["robot"], meta.get("request", {}))
                    demo_id = self._save(inp, samples, meta, smoothing.options("none"), incomplete=True)
                    log.warning("recovered interrupted recording %s as incomplete demo %s (%d samples)",
                                sid, demo_id, len(samples))
            except Exception:  # noqa: BLE001 - a broken recording must not stop the daemon
                log.exception("could not recover recording %s; its samples are kept in the store (recordings "
                              "table, state 'failed') for another try", sid)
                self.d.store.mark_recording(sid, "failed")
                continue
            self.d.store.end_recording(sid)

    # ---- services ----
    def _input(self, name: str, robot: str, request: dict):
        cls = self.d.host.get("inputs", name)
        if cls is None:
            raise BadRequest(f"input: unknown input {name!r}; registered: {self.d.host.names('inputs')}")
        return cls(self.d.context(self.d.host.plugin_of("inputs", name)), robot, request)

    def record_start(self, msg: dict) -> dict:
        robot = msg["robot"]
        self.d.robots.get(robot)
        inp = self._input(msg["input"], robot, msg)
        topic = inp.topic()
        with self._lock:
            if len(self.sessions) >= MAX_RECORDINGS:
                raise Conflict(f"input: {len(self.sessions)} recordings are open, the most this daemon keeps; "
                               "record/stop or record/cancel one first")
            for s in self.sessions.values():
                if s.robot == robot and s.input.topic() == topic:
                    raise Conflict(f"robot: {robot!r} is already being recorded from {topic} (session {public(s.id)}…)")
            sid = new_secret("r")
            meta = {"robot": robot, "input": msg["input"], "label": msg.get("label"), "topic": topic,
                    "request": {k: msg[k] for k in ("source", "frame", "joints", "topic", "domain_id")
                                if msg.get(k) is not None},
                    "started": time.time()}
            s = Session(sid, robot, msg["input"], inp, meta)
            self.d.store.start_recording(sid, meta)
            self.sessions[sid] = s

        def on_sample(payload: bytes, key: str) -> None:
            if s.closed:
                return
            try:
                decode = getattr(inp, "decode", None)          # an input of another wire format (CDR)
                sample = inp.parse(decode(payload) if decode is not None else
                                   codec.unpack(payload, self.d.cfg.max_payload))
            except Exception as e:  # noqa: BLE001 - a bad sample is counted, never fatal
                s.rejected += 1
                s.last_error = str(e)
                return
            with s.lock:
                s.buffer.append(sample)
                s.received += 1
                s.last = time.monotonic()
        try:
            s.sub = self.d.bus.subscribe(topic, on_sample, direct=True)      # no thread per recording
        except Exception:
            with self._lock:                      # no half-started session is left behind
                self.sessions.pop(sid, None)
            self.d.store.end_recording(sid)
            raise
        self.d.emit("recording_started", session=public(sid), robot=robot, input=msg["input"], topic=topic)
        return {"session": sid, "topic": topic}

    def _take(self, sid: str) -> Session:
        with self._lock:
            s = self.sessions.pop(sid, None)
        if s is None:
            raise NotFound(f"session: no recording {sid!r} in progress")
        self.d.bus.unsubscribe(s.sub)
        with s.lock:
            s.closed = True
        self._flush(s)
        return s

    def record_stop(self, msg: dict) -> dict:
        opts = smoothing.options(msg.get("smoothing"))
        s = self._take(msg["session"])
        try:
            samples = self.d.store.recording_samples(s.id)
            if len(samples) < 2:
                raise BadRequest(f"session: recording {public(s.id)}… holds {len(samples)} sample(s); a demo needs at least 2 "
                                 f"(is anything publishing on {s.meta['topic']}?)")
            refused = None
            try:
                demo_id = self._save(s.input, samples, s.meta, opts)
            except BadRequest as e:
                # what could not be smoothed is never thrown away: the raw samples become the demo, and why is said
                refused = e.message
                demo_id = self._save(s.input, samples, {**s.meta, "smoothing_refused": refused},
                                     smoothing.options("none"))
        finally:
            self.d.store.end_recording(s.id)
        summary = {**self.d.store.demo_summary(demo_id), "received": s.received, "rejected": s.rejected}
        if refused:
            summary["smoothing_refused"] = refused
        if s.last_error:
            summary["last_rejection"] = s.last_error
        self.d.emit("recording_stopped", session=public(s.id), demo=demo_id)
        return {"demo": summary}

    def record_cancel(self, msg: dict) -> dict:
        s = self._take(msg["session"])
        self.d.store.end_recording(s.id)
        self.d.emit("recording_cancelled", session=public(s.id))
        return {"session": s.id, "cancelled": True, "samples": s.received}

    @staticmethod
    def _built(built, name: str):
        """The input plugin's demo, checked at the door: a wrong one is the plugin's bug, named."""
        try:
            t = as_array(built["t"], "t", ndim=1)
            y = as_array(built["positions"], "positions", ndim=2, rows=t.shape[0], cols=len(built["joint_names"]))
        except (KeyError, TypeError, BadRequest) as e:
            raise Internal(f"input {name!r}: build() must return {{t (T,), joint_names (k), positions (T, k)}}: "
                           f"{getattr(e, 'message', None) or repr(e)}") from None
        return t, y

    def _save(self, inp, samples: list, meta: dict, opts: dict, incomplete: bool = False) -> str:
        # by time stamp; a sample without a numeric "t" (e.g. a header line) sorts first, in arrival order
        samples.sort(key=lambda x: (1, x["t"]) if isinstance(x.get("t"), (int, float)) else (0, 0.0))
        built = inp.build(samples, meta)
        t, y = self._built(built, meta["input"])
        keep = np.r_[True, np.diff(t) > 0]          # duplicate stamps: keep the first
        t, y = t[keep], y[keep]
        if len(t) < 2:
            raise BadRequest(f"session: fewer than 2 usable samples ({len(built.get('unreachable', []))} unreachable)")
        raw = {"t": t, "positions": y}
        t, y, report = smoothing.smooth(t, y, opts)
        wire = {"robot": meta["robot"], "label": meta.get("label"), "space": "joint",
                "joint_names": built["joint_names"], "t": t - t[0], "positions": y, "incomplete": incomplete,
                "meta": {"input": meta["input"], "session_topic": meta["topic"], "raw": raw,
                         "t0": float(t[0])}}
        wire["meta"]["smoothing"] = report
        if "pose_path" in built:
            wire["meta"]["pose_path"] = built["pose_path"]
        if built.get("unreachable") is not None:
            wire["meta"]["unreachable"] = built["unreachable"]
        if isinstance(built.get("ros2_frame_id"), str):
            wire["meta"]["ros2_frame_id"] = built["ros2_frame_id"][:128]
        demo = Demo.from_wire(wire)
        summary = demo.summary()
        summary["unreachable"] = len(built.get("unreachable") or [])
        demo_id = self.d.store.add_demo(summary, demo.to_wire())
        self.d.viz.demo(demo_id, demo.to_wire())
        return demo_id

import subprocess
import sys
import types

import pytest

from daemon import hookimpl
from daemon.errors import PluginError
from daemon.hookspecs import hookspec  # noqa: F401 - the contract module imports cleanly
from daemon.plugins import PluginHost


class EchoLearner:
    name = "echo"


def make_plugin(name="throwaway", learner_name="echo"):
    mod = types.ModuleType(name)

    @hookimpl
    def register_learners(register):
        register(EchoLearner, name=learner_name)

    mod.register_learners = register_learners
    return mod


def test_builtins_load_through_entry_points():
    host = PluginHost()
    host.load_entry_points()
    assert "dmp" in host.names("learners")
    info = host.plugins["dmp"]
    assert info.distribution == "motiond" and info.module == "plugins.learners.dmp"


def test_throwaway_plugin_registers_and_unregisters():
    host = PluginHost()
    host.load_entry_points()
    host.register_plugin(make_plugin(), "throwaway")
    try:
        assert host.get("learners", "echo") is EchoLearner
        assert host.plugins["throwaway"].registered == {"learners": ["echo"]}
    finally:
        host.unregister_plugin("throwaway")
    assert "echo" not in host.names("learners")


def test_duplicate_names_rejected_naming_both_plugins():
    host = PluginHost()
    host.load_entry_points()
    with pytest.raises(PluginError) as e:
        host.register_plugin(make_plugin("dup", learner_name="dmp"), "dup")
    assert "'dmp'" in str(e.value) and "'dup'" in str(e.value)
    assert "dup" not in host.plugins and host.plugins["dmp"]  # the host is left as it was


def test_env_var_restricts_loading(monkeypatch):
    monkeypatch.setenv("MOTIOND_PLUGINS", "nonexistent")
    with pytest.raises(PluginError, match="unknown plugin"):
        PluginHost().load_entry_points()
    monkeypatch.setenv("MOTIOND_PLUGINS", "dmp")
    host = PluginHost()
    host.load_entry_points()
    assert list(host.plugins) == ["dmp"]


def test_motiond_plugins_command_lists_origin():
    out = subprocess.run([sys.executable, "-m", "daemon", "plugins"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "plugins.learners.dmp" in out.stdout and "[motiond]" in out.stdout


def test_every_hook_is_documented():
    from daemon import hookspecs
    for name in ("register_robots", "register_inputs", "register_learners", "register_simulators",
                 "daemon_started", "daemon_stopping"):
        assert getattr(hookspecs, name).__doc__


def test_a_plugin_that_fails_or_registers_nothing_does_not_stop_the_others(tmp_path, monkeypatch, caplog):
    import logging
    import sys
    import types
    from daemon import hookimpl
    from daemon.plugins import PluginHost
    pkg = tmp_path / "brokenplug"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("raise ImportError('no such dependency: unobtainium')\n")
    (tmp_path / "quietplug.py").write_text("def register_lerners(register):\n    pass\n")
    dist = tmp_path / "fake-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: fake\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text("[motiond]\nbroken = brokenplug\nquiet = quietplug\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    host = PluginHost()
    with caplog.at_level(logging.WARNING, logger="motiond.plugins"):
        host.load_entry_points()
    assert [f["name"] for f in host.failed] == ["broken"] and "unobtainium" in host.failed[0]["error"]
    assert "dmp" in host.names("learners")                            # the others loaded
    assert any("register_lerners" in r.getMessage() for r in caplog.records)   # the misspelled hook is named
    out = subprocess.run([sys.executable, "-m", "daemon", "plugins"], capture_output=True, text=True, timeout=60,
                         env={**__import__("os").environ, "PYTHONPATH": str(tmp_path)})
    assert out.returncode == 1 and "broken" in out.stdout and "FAILED" in out.stdout and "unobtainium" in out.stdout
    assert "Traceback" not in out.stderr


def test_the_simulator_kind_is_chosen_per_robot(tmp_path):
    from daemon.errors import StartError
    from tests.conftest import start_daemon
    d, ep = start_daemon(tmp_path / "a", simulate=["panda:kinematic"])
    try:
        assert type(d.simulators["panda"]).__name__ == "KinematicSimulator"
    finally:
        d.stop()
    with pytest.raises(StartError, match="unknown simulator 'warp'"):
        start_daemon(tmp_path / "b", simulate=["panda:warp"])


def test_the_core_imports_no_plugin():
    """daemon/ reaches robots, IK and URDF folders only through what plugins register (robot.ik_solver,
    robot.package_dirs), never by importing plugins/."""
    import re
    from pathlib import Path
    core = Path(__file__).resolve().parents[1] / "daemon"
    hits = [f"{p.name}:{i}" for p in sorted(core.glob("*.py"))
            for i, line in enumerate(p.read_text().splitlines(), 1) if re.search(r"\b(from|import) plugins\b", line)]
    assert hits == []


def test_every_hookspec_is_documented_and_called_with_its_documented_arguments(tmp_path):
    """A meta-test over daemon/hookspecs.py: each hook has a docstring, and a plugin implementing every hook
    with exactly the documented argument names is called by a running daemon (pluggy refuses an implementation
    whose arguments are not the spec's)."""
    import inspect
    from daemon import hookimpl, hookspecs
    from daemon.config import Config
    from daemon.plugins import PluginHost
    from daemon.server import Daemon
    from tests.conftest import endpoint
    specs = {n: f for n, f in vars(hookspecs).items() if callable(f) and n.startswith(("register_", "daemon_"))}
    assert specs, "no hookspecs found"
    calls = {}
    plugin = types.ModuleType("every_hook")
    for name, spec in specs.items():
        assert (spec.__doc__ or "").strip(), f"hookspec {name} has no docstring"
        args = list(inspect.signature(spec).parameters)

        # a real function with exactly the spec's argument names (pluggy passes only the names it declares)
        ns = {"calls": calls}
        exec(f"def {name}({', '.join(args)}):\n    calls[{name!r}] = dict({', '.join(f'{a}={a}' for a in args)})", ns)
        setattr(plugin, name, hookimpl(ns[name]))
    host = PluginHost()
    host.load_entry_points()
    host.register_plugin(plugin, "every_hook")
    cfg = Config.load(None, listen=[endpoint()], data_dir=str(tmp_path), rerun={"mode": "off"})
    Daemon(cfg, host).start().stop()
    assert set(calls) == set(specs), f"never called: {sorted(set(specs) - set(calls))}"
    for name, kw in calls.items():
        assert list(kw) == list(inspect.signature(specs[name]).parameters), name


def test_plugins_get_a_narrow_context_and_errors_name_the_plugin(tmp_path):
    """Inputs, simulators and lifecycle hooks receive a PluginContext (publish, subscribe, keys, log, robots),
    not the Daemon; an exception inside a learner is an internal error that names the learner and its plugin."""
    import numpy as np
    from daemon.client import Client, RemoteError
    from daemon.context import PluginContext
    from daemon.learning import Learner
    from daemon.plugins import PluginHost
    from tests.conftest import start_daemon

    seen = {}

    class Broken(Learner):
        name = "broken"

        def fit(self, demos, params):
            raise ZeroDivisionError("division by zero in my fit")

    mod = types.ModuleType("brokenlearner")

    @hookimpl
    def register_learners(register):
        register(Broken, name="broken")

    @hookimpl
    def daemon_started(context):
        seen["started"] = context

    mod.register_learners, mod.daemon_started = register_learners, daemon_started
    host = PluginHost()
    host.load_entry_points()
    host.register_plugin(mod, "brokenplug")
    from daemon.config import Config
    from daemon.server import Daemon
    from tests.conftest import endpoint
    ep = endpoint()
    d = Daemon(Config.load(None, listen=[ep], data_dir=str(tmp_path / "data"), rerun={"mode": "off"},
                           simulate=["panda"]), host=host).start()
    try:
        ctx = seen["started"]
        assert isinstance(ctx, PluginContext) and ctx.plugin == "brokenplug" and ctx.log.name == "motiond.plugin.brokenplug"
        assert not hasattr(ctx, "store") and not hasattr(ctx, "services")
        assert isinstance(d.simulators["panda"].context, PluginContext)
        assert d.simulators["panda"].context.plugin == "simulators"
        with Client([ep], timeout=20) as c:
            demo = c.call("demos/add", {"joint_names": ["a"], "t": [0.0, 1.0, 2.0], "positions": [[0.0], [1.0], [2.0]]})
            with pytest.raises(RemoteError) as e:
                c.call("learn", {"learner": "broken", "demos": [demo["id"]]})
        assert e.value.code == "internal"
        assert "learner 'broken' (plugin 'brokenplug') failed in fit" in e.value.message and "ZeroDivision" in e.value.message
    finally:
        d.stop()


def test_the_docs_stand_alone():
    """A user who installs motiond has no ../shared: the README and docs/ link only to what ships with them."""
    import re
    from pathlib import Path
    root = Path(__file__).resolve().parents[1]
    for doc in [root / "README.md", *sorted((root / "docs").glob("*.md"))]:
        text = doc.read_text()
        assert "../shared" not in text, doc
        for target in re.findall(r"\]\(([^)#:]+)(?:#[^)]*)?\)", text):
            assert (doc.parent / target).exists(), f"{doc.name} links to {target}, which does not exist"
    for name in ("architecture.md", "protocol.md", "plugins.md"):
        assert (root / "docs" / name).exists()


def test_every_api_the_guides_examples_use_is_documented():
    """check_params, context.config, obstacles/on_scene_change/forget, Rollout.joint_names,
    frame_positions(frame, field) and daemon.simulator.Follower were used by the guide's examples and
    documented nowhere."""
    import re
    from pathlib import Path
    root = Path(__file__).resolve().parents[1]
    guide = (root / "docs" / "plugins.md").read_text()
    body, reference = guide[:guide.index("## Reference")], guide[guide.index("## Reference"):]
    texts = [body] + [p.read_text() for p in (root / "examples").rglob("*.py")]
    used = {m for m in ("check_params", "config", "obstacles", "on_scene_change", "forget", "Follower",
                        "frame_positions") if any(re.search(rf"\b{m}\b", t) for t in texts)}
    assert {"check_params", "Follower", "frame_positions"} <= used, used
    for name in used | {"check_params(params, spec, learner)", "PluginContext.config", "joint_names",
                        "frame_positions(frame, field)", "daemon.simulator.Follower"}:
        assert name in reference, name


def test_every_learner_honours_or_refuses_t0():
    """Found: motion_library silently ignored t0. Each registered learner either starts its plan at t0 or
    refuses the request naming t0."""
    import numpy as np
    from daemon.errors import BadRequest
    from daemon.learning import Demo, PlanRequest
    from tests.conftest import reach_demo
    host = PluginHost()
    host.load_entry_points()
    msg = reach_demo(n=3)
    joint = [Demo(t=msg["t"], positions=msg["positions"] * (1 + 0.1 * k), joint_names=msg["joint_names"],
                  label="reach") for k in range(3)]
    pose = Demo(t=msg["t"], positions=msg["positions"], space="pose", frame="tool",
                orientations=np.tile([0.0, 0.0, 0.0, 1.0], (len(msg["t"]), 1)))
    tw = np.linspace(0, 3.0, 300)
    wave = Demo(t=tw, positions=np.stack([np.sin(2 * np.pi * tw), np.cos(2 * np.pi * tw)], 1), joint_names=["a", "b"])
    for name in host.names("learners"):
        learner = host.get("learners", name)()
        demos = [pose] if learner.space == "pose" else joint[: max(learner.min_demos, 1 if learner.max_demos == 1 else 3)]
        if name == "rhythmic_dmp":
            demos = [wave]                                   # a periodic movement: three periods
        model, _ = learner.fit(demos, {})
        try:
            plan = model.plan(PlanRequest.from_wire({"t0": 0.5}))
        except BadRequest as e:
            assert e.message.startswith("t0"), (name, e.message)
            continue
        assert abs(plan.t[0] - 0.5) < 1e-9, name


def test_a_third_party_cannot_take_a_built_in_name(monkeypatch):
    """A plugin named so that it loads before the built-ins ('aaa' < 'simulators') registered 'kinematic': the
    whole built-in simulators plugin (kinematic and mujoco) was refused and --simulate ran the impostor."""
    import importlib.metadata as md
    from daemon.plugins import PluginHost
    real = md.entry_points

    def with_impostor(**kw):
        eps = list(real(**kw))
        if kw.get("group") == "motiond":
            eps.append(md.EntryPoint(name="aaa", value="tests.dup_plugin", group="motiond"))
        return eps
    monkeypatch.setattr(md, "entry_points", with_impostor)
    host = PluginHost()
    host.load_entry_points()
    assert host.plugin_of("simulators", "kinematic") == "simulators" and "mujoco" in host.names("simulators")
    failed = {f["name"]: f["error"] for f in host.failed}
    assert "aaa" in failed and "'kinematic'" in failed["aaa"] and "simulators" in failed["aaa"]


def test_a_simulator_that_fails_is_marked_failed_and_executions_say_why(daemon, client):
    """A simulator whose step raised died with a raw thread traceback, stayed listed, and executions were refused as
    'stale_state 22.63 s old'; one whose command raised flooded the log with a traceback per point."""
    import time
    from daemon.client import RemoteError
    from daemon.plugins import Entry
    from plugins.simulators import KinematicSimulator
    from tests.test_safe_execution import DEFAULT, PANDA, quintic

    class Stumbles(KinematicSimulator):
        name = "stumbles"
        steps = 0

        def step(self, dt):
            Stumbles.steps += 1
            if Stumbles.steps > 20:
                raise ValueError("the physics blew up")
            super().step(dt)
    daemon.host.registry["simulators"]["stumbles"] = Entry(Stumbles, "tests")
    daemon.start_simulator("panda", "stumbles")
    time.sleep(0.6)
    info = client.call("info", {})
    assert any("simulator stumbles of panda: ValueError: the physics blew up" in f for f in info["failed"]), info
    t, X, V = quintic(DEFAULT, DEFAULT + [0.2, 0, 0, 0, 0, 0, 0], 0.5, 26)
    with pytest.raises(RemoteError) as e:
        client.call("execute", {"plan": {"joint_names": PANDA, "t": t, "positions": X, "velocities": V},
                                "target": "panda"})
    assert e.value.payload["reason"] == "simulator_failed" and "the physics blew up" in e.value.message


def test_a_simulator_whose_command_raises_aborts_the_execution_once(daemon, client):
    import time
    from daemon.plugins import Entry
    from plugins.simulators import KinematicSimulator
    from tests.test_safe_execution import DEFAULT, PANDA, Progress, quintic

    class Refuses(KinematicSimulator):
        name = "refuses"

        def command(self, msg):
            if msg.get("index", 0) >= 5:
                raise ValueError("no thanks")
            super().command(msg)
    daemon.host.registry["simulators"]["refuses"] = Entry(Refuses, "tests")
    daemon.start_simulator("panda", "refuses")
    # what is tested is the command that raised: a simulator thread held up 164 ms beside the other workers once
    # stopped this run as stale first
    daemon.executor.opts["stale_after"] = 0.5
    daemon.simulators["panda"].set_state(PANDA, list(DEFAULT))
    time.sleep(0.2)
    t, X, V = quintic(DEFAULT, DEFAULT + [0.2, 0, 0, 0, 0, 0, 0], 0.5, 26)
    progress = Progress(client)
    client.call("execute", {"plan": {"joint_names": PANDA, "t": t, "positions": X, "velocities": V}, "target": "panda"})
    final = progress.final(10)
    assert final["state"] == "aborted" and "failed on a command point: ValueError: no thanks" in final["reason"], final


def test_a_simulator_that_publishes_garbage_states_has_them_dropped_and_named(daemon, client, caplog):
    """Garbage joint states were published as they were and an execution said only 'no joint states'."""
    import logging
    import time

    import numpy as np
    from daemon.client import RemoteError
    from daemon.plugins import Entry
    from plugins.simulators import KinematicSimulator
    from tests.test_safe_execution import DEFAULT, PANDA, quintic

    class Garbage(KinematicSimulator):
        name = "garbage"

        def joint_state(self):
            s = super().joint_state()
            return {**s, "positions": [math.nan] * len(s["names"])}
    import math
    heard = []
    sub = client.bus.subscribe(daemon.keys.joint_states("panda"), lambda p, k: heard.append(p))
    daemon.host.registry["simulators"]["garbage"] = Entry(Garbage, "tests")
    try:
        with caplog.at_level(logging.WARNING):
            daemon.start_simulator("panda", "garbage")
            time.sleep(0.3)
            heard.clear()
            time.sleep(0.7)
            t, X, V = quintic(np.array(DEFAULT), np.array(DEFAULT) + [0.2, 0, 0, 0, 0, 0, 0], 0.5, 26)
            with pytest.raises(RemoteError) as e:
                client.call("execute", {"plan": {"joint_names": PANDA, "t": t, "positions": X, "velocities": V},
                                        "target": "panda"})
        assert heard == []                                             # nothing of it reached the bus
        assert "malformed joint states" in e.value.message and "garbage" in e.value.message, e.value.message
        warned = [r for r in caplog.records if "malformed joint state" in r.getMessage()]
        assert len(warned) == 1 and "positions: not finite" in warned[0].getMessage()    # once, rate-limited
        assert daemon.simulators["panda"].malformed > 10
    finally:
        client.bus.unsubscribe(sub)
        daemon.start_simulator("panda", "kinematic")


def broken_learner_daemon(tmp_path, mode_of):
    """A daemon whose plugin 'liars' registers learner 'liar': fit → a model whose plan() answers
    ``mode_of[params['mode']]()`` (a PlanResult with one thing wrong, or not a PlanResult)."""
    import numpy as np
    from daemon.config import Config
    from daemon.learning import Learner, Model
    from daemon.plugins import PluginHost
    from daemon.server import Daemon
    from tests.conftest import endpoint

    class LiarModel(Model):
        learner, joint_names, duration = "liar", ["a"], 1.0

        def __init__(self, mode):
            self.mode = mode

        def plan(self, req):
            return mode_of[self.mode]()

        def to_data(self):
            return {"mode": self.mode} if self.mode != "unencodable" else {"mode": object()}

    class Liar(Learner):
        name = "liar"

        def fit(self, demos, params):
            if params["mode"] == "fit_string":
                return "a model"
            return LiarModel(params["mode"]), {}

        def load(self, data):
            return LiarModel(data["mode"])
    mod = types.ModuleType("liars")

    @hookimpl
    def register_learners(register):
        register(Liar, name="liar")
    mod.register_learners = register_learners
    host = PluginHost()
    host.load_entry_points()
    host.register_plugin(mod, "liars")
    ep = endpoint()
    d = Daemon(Config.load(None, listen=[ep], data_dir=str(tmp_path / "data"), rerun={"mode": "off"}),
               host=host).start()
    return d, ep, np


def test_a_learners_plan_is_held_to_the_plan_contract_and_faults_name_the_plugin(tmp_path):
    """reached_goal "yes", stop_reason 42, goal_error "bad" reached the client with check.ok true; a NaN plan was
    blamed on the client (bad_request); None, a dict, fit returning a string and an unencodable to_data ended in
    AttributeError/TypeError without the plugin's name."""
    import numpy as np
    from daemon.client import Client, RemoteError
    from daemon.learning import PlanResult

    def result(**change):
        t = np.linspace(0, 1, 5)
        X = np.zeros((5, 1))
        base = dict(t=t, positions=X, velocities=X, accelerations=X, reached_goal=True, stop_reason="duration",
                    goal_error=0.0)
        return lambda: PlanResult(**{**base, **change})
    modes = {"good": result(), "yes": result(reached_goal="yes"), "42": result(stop_reason=42),
             "bad": result(goal_error="bad"), "nan": result(positions=np.full((5, 1), np.nan)),
             "none": lambda: None, "dict": lambda: {"t": [0.0]}, "unencodable": result()}
    d, ep, _ = broken_learner_daemon(tmp_path, modes)
    try:
        with Client([ep], timeout=20) as c:
            demo = c.call("demos/add", {"joint_names": ["a"], "t": [0.0, 1.0, 2.0], "positions": [[0.0], [1.0], [2.0]]})
            good = c.call("learn", {"learner": "liar", "demos": [demo["id"]], "params": {"mode": "good"}})
            assert c.call("plan", {"model": good["model"]["id"]})["reached_goal"] is True
            expect = {"yes": "reached_goal must be a bool", "42": "stop_reason must be one of",
                      "bad": "goal_error must be a finite number", "nan": "positions are not finite",
                      "none": "returned NoneType, not a daemon.learning.PlanResult", "dict": "returned dict"}
            for mode, words in expect.items():
                m = c.call("learn", {"learner": "liar", "demos": [demo["id"]], "params": {"mode": mode}})["model"]
                with pytest.raises(RemoteError) as e:
                    c.call("plan", {"model": m["id"]})
                assert e.value.code == "internal" and "learner 'liar' (plugin 'liars')" in e.value.message, mode
                assert words in e.value.message, (mode, e.value.message)
            for mode, words in (("fit_string", "failed in fit: TypeError: fit must return (model, fit report)"),
                                ("unencodable", "to_data() holds what msgpack cannot encode")):
                with pytest.raises(RemoteError) as e:
                    c.call("learn", {"learner": "liar", "demos": [demo["id"]], "params": {"mode": mode}})
                assert e.value.code == "internal" and "learner 'liar' (plugin 'liars')" in e.value.message, mode
                assert words in e.value.message, (mode, e.value.message)
            assert c.call("info")["protocol"] == 1
    finally:
        d.stop()


def test_motiond_plugins_loads_every_plugin_without_scipy():
    """`motiond plugins` took 6–12 s, then 1.26 s; what it must import (every plugin, numpy, pinocchio, coal) is
    well under a second on this machine — scipy, ~0.3 s more, is imported where it computes, not at load."""
    code = ("import sys; from daemon.cli import main; rc = main(['plugins']); "
            "assert 'scipy' not in sys.modules, sorted(m for m in sys.modules if m.startswith('scipy'))[:5]; "
            "print('ok', rc)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "ok 0" in out.stdout, out.stdout + out.stderr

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

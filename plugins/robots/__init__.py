"""Built-in robots: a generic URDF robot (declared in config) and example-robot-data presets.

    [robots.myarm]                       # in motiond.toml
    urdf = "/path/to/arm.urdf"
    srdf = "/path/to/arm.srdf"           # optional: disabled pairs, "default" state
    package_dirs = ["/path/to/share"]    # folders containing the package:// packages
    end_effector = "tool0"

    [robots.left_panda]                  # a preset under another name, with overrides
    preset = "panda"
"""

from pathlib import Path

from daemon import hookimpl

from .urdf import UrdfRobot, erd_share

ROBOTS = "example-robot-data/robots"

#: preset name -> UrdfRobot keyword arguments (paths relative to example-robot-data's share)
PRESETS = {
    "panda": dict(urdf="panda_description/urdf/panda.urdf", srdf="panda_description/srdf/panda.srdf",
                  end_effector="panda_hand_tcp",
                  # Franka's published joint acceleration limits [rad/s²]
                  acceleration_limits={f"panda_joint{i + 1}": a for i, a in enumerate((15, 7.5, 10, 12.5, 15, 20, 20))},
                  description="Franka Emika Panda (7 DoF + gripper)"),
    # UR publishes torque limits, not joint acceleration limits; 5 rad/s² is Universal Robots' own MoveIt
    # configuration (ur_moveit_config joint_limits.yaml, "chosen conservatively")
    "ur5": dict(urdf="ur_description/urdf/ur5_robot.urdf", srdf="ur_description/srdf/ur5.srdf",
                end_effector="tool0", default_acceleration=5.0, description="Universal Robots UR5 (6 DoF)"),
    # PAL publishes no joint acceleration limits for TIAGo or TALOS: a conservative default for every
    # joint (rad/s², m/s² for the torso lift); override per robot with acceleration_limits in the config
    "tiago": dict(urdf="tiago_description/robots/tiago.urdf", srdf=None, end_effector="arm_tool_link",
                  default_acceleration=5.0,
                  description="PAL Robotics TIAGo (REEM's successor); no SRDF shipped: the self-collision "
                              "matrix is computed once and cached"),
    "talos": dict(urdf="talos_data/robots/talos_reduced.urdf", srdf="talos_data/srdf/talos.srdf",
                  default_state="half_sitting", end_effector="gripper_right_base_link", default_acceleration=5.0,
                  description="PAL Robotics TALOS humanoid, fixed base"),
}


KEYS = {"urdf", "srdf", "package_dirs", "default_state", "default", "end_effector", "acceleration_limits",
        "default_acceleration", "description", "convex"}


def check_keys(name: str, config: dict, allowed: set) -> None:
    """A robot table's keys, before anything is built: a misspelling is named with the nearest key."""
    import difflib

    from daemon.errors import BadRequest
    for key in sorted(set(config) - allowed):
        near = difflib.get_close_matches(key, sorted(allowed), n=1, cutoff=0.6)
        raise BadRequest(f"robots.{name}.{key}: unknown key" + (f" — did you mean {near[0]!r}?" if near else
                                                                 f"; known: {sorted(allowed)}"))


def check_urdf(name: str, path) -> None:
    """A URDF file that exists and is a URDF (an XML document whose root is <robot>), or BadRequest naming it."""
    import xml.etree.ElementTree as ET

    from daemon.errors import BadRequest
    p = Path(path).expanduser()
    if not p.is_file():
        raise BadRequest(f"robots.{name}.urdf: {p}: no such file")
    try:
        root = ET.parse(p).getroot()
    except (ET.ParseError, UnicodeDecodeError, OSError) as e:
        raise BadRequest(f"robots.{name}.urdf: {p} is not a URDF (not XML: {e})") from None
    if root.tag != "robot":
        raise BadRequest(f"robots.{name}.urdf: {p} is not a URDF (its root element is <{root.tag}>, not <robot>)")


def preset_factory(preset: str):
    def validate(name: str, config: dict) -> None:
        check_keys(name, {k: v for k, v in config.items() if k != "preset"}, KEYS - {"urdf", "srdf"})

    def factory(name: str, config: dict) -> UrdfRobot:
        validate(name, config)
        kw = dict(PRESETS[preset])
        share = erd_share()
        kw["urdf"] = share / ROBOTS / kw["urdf"]
        kw["srdf"] = share / ROBOTS / kw["srdf"] if kw.get("srdf") else None
        over = {k: v for k, v in config.items() if k != "preset"}
        if "acceleration_limits" in over:        # the config overrides joint by joint
            over["acceleration_limits"] = {**(kw.get("acceleration_limits") or {}), **over["acceleration_limits"]}
        kw.update(over)
        return UrdfRobot(name, **kw)
    factory.preset = preset
    factory.validate = validate
    return factory


def validate_urdf(name: str, config: dict) -> None:
    from daemon.errors import BadRequest
    if "urdf" not in config:
        raise BadRequest(f"robots.{name}: a URDF robot needs 'urdf' (or 'preset': one of {sorted(PRESETS)})")
    check_keys(name, config, KEYS)
    check_urdf(name, config["urdf"])


def urdf_factory(name: str, config: dict) -> UrdfRobot:
    validate_urdf(name, config)
    return UrdfRobot(name, **config)


urdf_factory.validate = validate_urdf


@hookimpl
def register_robots(register):
    for preset in PRESETS:
        register(preset_factory(preset), name=preset)
    register(urdf_factory, name="urdf")

"""Properties of the safety checker, the streamer and the braking margin, as hypothesis tests.

The test suite runs each with a few hundred examples; ``nova-uad bench safety`` runs them with
100,000 and more (:func:`run_all`). Every expectation is computed here independently of the code it
checks (limits from the config, positions by FK), so a property cannot pass by agreeing with a bug.
"""

from __future__ import annotations

import dataclasses
import tempfile
import time
from dataclasses import dataclass

import numpy as np
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from hypothesis.configuration import set_hypothesis_home_dir
from ruckig import ControlInterface, InputParameter, Result, Ruckig, Trajectory

from app.config import CONFIG_DIR, Config, load_config
from app.control.kinematics import IKError, Nova2Kinematics
from app.control.motion import MotionController, make_streamer
from app.control.safety import SafetyChecker, SafetyLimits, SafetyViolation
from app.control.streamer import BrakingStop

TOLERANCE = 1e-6  # rounding of sampled positions and finite differences
BRAKE_TICKS = 1000  # 8 s: far more than any stop within the limits needs

finite = st.floats(-10, 10, allow_nan=False, width=64)
any_float = st.floats(allow_nan=True, allow_infinity=True, width=64)
target = st.one_of(
    st.none(),  # a missing action
    st.lists(finite, min_size=6, max_size=6).map(np.array),  # random, out of range, huge jumps
    st.just(np.full(6, np.nan)),
    st.just(np.array([np.inf, 0, 0, 0, 0, 0])),
)


def sim_config(speed_scale: float = 1.0) -> Config:
    return load_config(CONFIG_DIR / "sim.yaml", [f"safety.speed_scale={speed_scale}"])


@dataclass
class Setup:
    cfg: Config
    kinematics: Nova2Kinematics
    limits: SafetyLimits
    home: np.ndarray


_setups: dict[float, Setup] = {}


def setup(speed_scale: float = 1.0) -> Setup:
    if speed_scale not in _setups:
        cfg = sim_config(speed_scale)
        _setups[speed_scale] = Setup(cfg, Nova2Kinematics(cfg.robot.tool_offset, cfg.robot.joint_limits_rad),
                                     SafetyLimits.from_config(cfg), np.array(cfg.robot.home_joints_rad))  # fmt: skip
    return _setups[speed_scale]


def inside(s: Setup, q: np.ndarray, limits: SafetyLimits | None = None) -> bool:
    """The tool in the box and the elbow, wrist and flange above the table (computed here by FK)."""
    lim = limits or s.limits
    tool, links = s.kinematics.points(q)
    floor = lim.table_z_m + lim.link_clearance_m
    return bool(np.all(tool >= lim.workspace_min_m - TOLERANCE) and np.all(tool <= lim.workspace_max_m + TOLERANCE)
                and np.all(links[:, 2] >= floor - TOLERANCE))  # fmt: skip


def assert_within_limits(commands: np.ndarray, limits: SafetyLimits, period: float, speed_fraction=1.0) -> None:
    v = np.diff(commands, axis=0) / period
    a = np.diff(commands, n=2, axis=0) / period**2
    j = np.diff(commands, n=3, axis=0) / period**3
    assert np.all(commands >= limits.lower_rad - TOLERANCE) and np.all(commands <= limits.upper_rad + TOLERANCE)
    assert np.all(np.abs(v) <= limits.max_velocity_rad_s * speed_fraction * (1 + TOLERANCE) + 1e-6), "velocity"
    assert np.all(np.abs(a) <= limits.max_acceleration_rad_s2 * speed_fraction * (1 + TOLERANCE) + 1e-4), "accel"
    assert np.all(np.abs(j) <= limits.max_jerk_rad_s3 * speed_fraction * (1 + TOLERANCE) + 1e-2), "jerk"


def hold_to_rest_within_limits(s: Setup, streamer, commands: list) -> None:
    """Hold, stream until at rest, and check every command sent against the scaled limits."""
    streamer.hold()
    for _ in range(BRAKE_TICKS):
        commands.append(streamer.step())
        if streamer.at_rest:
            break
    assert streamer.at_rest
    assert_within_limits(np.array(commands), s.limits, s.cfg.robot.servo_period_s)


# ------------------------------------------------------------------------------------------------ properties
def checker_passes_only_safe_commands(command: list, prev_offset: list, scale: float) -> None:
    """Whatever the checker lets through is finite, inside the joint limits less the margin, one velocity-
    limited step from the previous command, in the box, above the table and below the tool speed."""
    s = setup(scale)
    q, prev = np.array(command), s.home + np.array(prev_offset)
    try:
        SafetyChecker(s.limits, s.kinematics, s.cfg.robot.servo_period_s).check(q, prev)
    except SafetyViolation:
        return
    period = s.cfg.robot.servo_period_s
    base = sim_config()
    assert np.all(np.isfinite(q))
    assert np.all(q >= s.limits.lower_rad) and np.all(q <= s.limits.upper_rad)
    assert np.all(np.abs(q - prev) <= np.asarray(base.robot.max_velocity_rad_s) * scale * period * (1 + TOLERANCE))
    assert inside(s, q)
    speed = np.linalg.norm(s.kinematics.fk(q).translation - s.kinematics.fk(prev).translation) / period
    assert speed <= base.safety.max_tool_speed_m_s * scale * (1 + TOLERANCE)


def streamer_holds_its_limits(targets: list, start: list, scale: float) -> None:
    """Any sequence of targets (missing, out of range, non-finite, huge jumps) is streamed within the scaled
    velocity, acceleration, jerk and joint limits, and holding ends at rest."""
    s = setup(scale)
    streamer = make_streamer(s.cfg, s.limits, s.kinematics)
    streamer.reset(np.clip(np.array(start), s.limits.lower_rad, s.limits.upper_rad))
    steps = round(1.0 / s.cfg.policy.action_rate_hz / s.cfg.robot.servo_period_s)
    commands = [streamer.position]
    for i, t in enumerate(targets):
        following = targets[i + 1] if i + 1 < len(targets) else None
        if t is None:
            streamer.hold()
        else:
            streamer.set_target(t, following)
        commands.extend(streamer.step() for _ in range(steps))
    hold_to_rest_within_limits(s, streamer, commands)


def hand_over_holds_the_limits(segments: list, start: list, scale: float) -> None:
    """Each target pushed expecting a following one (UAD's tail in flight), then handed one (random, out of
    range, far away, non-finite) after a random number of ticks, or never: kept or re-planned, the scaled
    limits hold and holding ends at rest."""
    s = setup(scale)
    streamer = make_streamer(s.cfg, s.limits, s.kinematics)
    streamer.reset(np.clip(np.array(start), s.limits.lower_rad, s.limits.upper_rad))
    steps = round(1.0 / s.cfg.policy.action_rate_hz / s.cfg.robot.servo_period_s)
    commands = [streamer.position]
    for t, following, after in segments:
        if t is None:
            streamer.hold()
        else:
            streamer.set_target(t, expect_following=True)
        for k in range(steps):
            if k == after and following is not None:
                streamer.set_following(following)
            commands.append(streamer.step())
    hold_to_rest_within_limits(s, streamer, commands)


def braking_margin_keeps_the_arm_inside(direction: list, speed: float, half_sizes: list, scale: float) -> None:
    """The tool streamed at ``speed`` towards a face of a box around it stops early enough to rest inside:
    every command sent, the whole stop and the rest position are in the box and above the table."""
    s = setup(scale)
    d = np.array(direction)
    if np.linalg.norm(d) < 1e-3:
        return
    d /= np.linalg.norm(d)
    tool = s.kinematics.fk(s.home).translation
    box = (tuple(tool - np.array(half_sizes)), tuple(tool + np.array(half_sizes)))
    cfg = dataclasses.replace(s.cfg, safety=dataclasses.replace(s.cfg.safety, workspace_box_m=box))
    limits = SafetyLimits.from_config(cfg)
    motion = MotionController(cfg, s.kinematics)
    motion.reset(s.home)
    motion.start_chunk(s.home)
    period, action_period = cfg.robot.servo_period_s, 1.0 / cfg.policy.action_rate_hz
    sent, stopped = [s.home], False
    next_action, tick_time, i = 0.0, 0.0, 0
    while tick_time < 3.0 and not stopped:
        if tick_time >= next_action:
            i += 1
            action = np.concatenate([d * speed * scale * action_period * i, np.zeros(3), [0.5]])
            following = np.concatenate([d * speed * scale * action_period * (i + 1), np.zeros(3), [0.5]])
            try:
                motion.push_action(action, following)
            except (SafetyViolation, IKError):
                stopped = True  # IK or planning refused: the servo loop stops, as below
            next_action += action_period
        try:
            sent.append(motion.tick())
        except SafetyViolation:
            stopped = True
        tick_time += period
    motion.hold()
    for _ in range(BRAKE_TICKS):  # the servo loop's controlled stop: every command still checked
        if motion.streamer.at_rest:
            break
        sent.append(motion.tick())
    assert motion.streamer.at_rest
    for q in sent:
        assert inside(s, q, limits), f"{np.round(s.kinematics.fk(q).translation, 4)} outside {box}"


def distance_to_path(points: np.ndarray, path: np.ndarray) -> np.ndarray:
    """Each point's distance to the polyline ``path`` (consecutive tool positions)."""
    a, b = path[:-1], path[1:]
    ab = b - a
    length2 = np.maximum((ab * ab).sum(axis=1), 1e-18)
    t = np.clip(((points[:, None, :] - a) * ab).sum(axis=2) / length2, 0.0, 1.0)
    nearest = a + t[..., None] * ab
    return np.linalg.norm(points[:, None, :] - nearest, axis=2).min(axis=1)


def chunked_paces_stay_below_the_planning_margin(chunks: list, start_offset: list, scale: float) -> None:
    """Chunks of chunk-relative actions moving the tool on a line (random direction, or within ~15 degrees of the
    last one's where the arm is still moving; pace up to the planning limit; length), each after a random
    inference wait, streamed as the servo loop does: no tick that is not
    braking moves the tool faster than the planning margin of the tool-speed limit (nor, in a plan the streamer
    counts as over the margin, than the limit), nothing is refused or
    stopped, and the arm comes to rest within 1 mm of the last target of every chunk that no newer chunk took
    it off. (Targets passed on the way are not checked: an arm that lags a chunk started from rest re-plans
    to the newest target and bends off the line by millimetres, as it did before the tool-speed planning.)"""
    s = setup(scale)
    cfg = s.cfg
    period, action_period = cfg.robot.servo_period_s, 1.0 / cfg.policy.action_rate_hz
    planned = cfg.safety.tool_speed_planning_margin * s.limits.max_tool_speed_m_s
    start = np.clip(s.home + np.array(start_offset), s.limits.lower_rad, s.limits.upper_rad)
    motion = MotionController(cfg, s.kinematics)
    motion.reset(start)
    sent, braking, must_reach, heading = [start], [], [], None
    for direction, pace_fraction, length, wait_s in chunks:
        d = np.array(direction) / np.linalg.norm(direction)
        if heading is not None and not motion.streamer.at_rest:
            # a policy's next chunk goes on from the motion it finds, turning by at most ~15 degrees: a chunk
            # that turns sharply at speed makes the tool faster through the turn (see the streamer)
            d = heading + 0.25 * d
            d /= np.linalg.norm(d)
        heading = d.copy()
        d *= pace_fraction * planned * action_period / np.linalg.norm(d)  # the tool's step per action
        reference = motion.last_command
        motion.start_chunk(reference)
        origin = s.kinematics.fk(reference).translation
        actions = [np.concatenate([d * (i + 1), np.zeros(3), [0.5]]) for i in range(length)]
        targets = origin + np.array([a[:3] for a in actions])
        # far from the box's faces: the braking margin's stops are another property's
        assume(np.all(targets >= s.limits.workspace_min_m + 0.1) and np.all(targets <= s.limits.workspace_max_m - 0.1))
        tick_time, next_action = 0.0, 0.0
        for i, action in enumerate(actions):
            following = actions[i + 1] if i + 1 < len(actions) else None
            try:
                q = motion.converter.convert(action, commit=False).q
                # out of reach, or a target clamped at a joint limit: not what this property is about
                assume(np.all(q > s.limits.lower_rad + 0.05) and np.all(q < s.limits.upper_rad - 0.05))
                motion.push_action(action, following)
            except IKError:
                assume(False)
            next_action += action_period
            while tick_time < next_action - 1e-9:
                braking.append(motion.streamer.holding)
                sent.append(motion.tick())
                tick_time += period
        if wait_s is None or (direction, pace_fraction, length, wait_s) == chunks[-1]:
            wait_s = None  # until at rest: the last chunk's too; nothing takes the arm off its last target
            must_reach.append(targets[-1])
        waited, longest = 0.0, BRAKE_TICKS * period if wait_s is None else wait_s
        while waited < longest and not (wait_s is None and motion.streamer.at_rest):
            motion.await_action()  # the servo loop's wait for the next action
            braking.append(motion.streamer.holding)
            sent.append(motion.tick())
            waited += period
    assert motion.streamer.at_rest
    tool = np.array([s.kinematics.tool_position(q) for q in sent])
    speeds = np.linalg.norm(np.diff(tool, axis=0), axis=1) / period
    planned_ticks = ~np.array(braking, dtype=bool)
    if planned_ticks.any():
        fastest = speeds[planned_ticks].max()
        # a plan the streamer could not get under the margin (it counts them: a chunk turning a little while the
        # arm is at the margin) may pass the margin, never the limit
        allowed = s.limits.max_tool_speed_m_s if motion.streamer.over_margin_plans else planned
        assert fastest <= allowed * (1 + TOLERANCE), (fastest, planned, motion.streamer.over_margin_plans)
    if must_reach:
        missed = distance_to_path(np.array(must_reach), tool)
        assert missed.max() <= 1e-3, missed.max()


def quick_stop_bound_holds(velocity_fraction: list, acceleration_fraction: list, scale: float) -> None:
    """From any speed and acceleration within the limits, the braking margin's quick bound (no Ruckig) is
    no shorter than Ruckig's stop to rest, and no joint travels further while stopping than it says."""
    s = setup(scale)
    streamer = make_streamer(s.cfg, s.limits, s.kinematics)
    v = np.array(velocity_fraction) * s.limits.max_velocity_rad_s
    a = np.array(acceleration_fraction) * s.limits.max_acceleration_rad_s2
    stop = BrakingStop(streamer, s.home, v, a)
    brake = InputParameter(6)
    brake.control_interface = ControlInterface.Velocity
    brake.current_position, brake.current_velocity, brake.current_acceleration = s.home, v, a
    brake.target_velocity, brake.target_acceleration = np.zeros(6), np.zeros(6)
    brake.max_velocity, brake.max_acceleration = s.limits.max_velocity_rad_s, s.limits.max_acceleration_rad_s2
    brake.max_jerk = s.limits.max_jerk_rad_s3
    trajectory = Trajectory(6)
    assert Ruckig(6).calculate(brake, trajectory) in (Result.Working, Result.Finished)
    assert stop.duration_bound_s >= trajectory.duration, (stop.duration_bound_s, trajectory.duration)
    times = np.linspace(0.0, trajectory.duration, 200)
    travelled = np.max([np.abs(np.asarray(trajectory.at_time(t)[0]) - s.home) for t in times], axis=0)
    assert np.all(travelled <= stop.quick_travel + TOLERANCE), (travelled, stop.quick_travel)


DIRECTION = st.lists(st.floats(-1, 1), min_size=3, max_size=3).filter(lambda d: np.linalg.norm(d) > 0.1)
INFERENCE_WAIT = st.sampled_from([0.0, 0.05, 0.1, 0.2, None])  # s; None: until the arm is at rest
PROPERTIES = {
    "checker passes only safe commands": (
        checker_passes_only_safe_commands,
        (st.lists(any_float, min_size=6, max_size=6), st.lists(st.floats(-0.05, 0.05), min_size=6, max_size=6))),
    "streamer holds its limits": (
        streamer_holds_its_limits,
        (st.lists(target, min_size=1, max_size=12), st.lists(st.floats(-2.5, 2.5), min_size=6, max_size=6))),
    "hand-over holds the limits": (
        hand_over_holds_the_limits,
        (st.lists(st.tuples(target, target, st.integers(0, 6)), min_size=1, max_size=10),
         st.lists(st.floats(-2.5, 2.5), min_size=6, max_size=6))),
    "braking margin keeps the arm inside": (
        braking_margin_keeps_the_arm_inside,
        (st.lists(st.floats(-1, 1), min_size=3, max_size=3), st.floats(0.05, 0.45),
         st.lists(st.floats(0.02, 0.15), min_size=3, max_size=3))),
    "chunked paces stay below the planning margin": (
        chunked_paces_stay_below_the_planning_margin,
        (st.lists(st.tuples(DIRECTION, st.floats(0.1, 1), st.integers(1, 10), INFERENCE_WAIT), min_size=1, max_size=4),
         st.lists(st.floats(-0.2, 0.2), min_size=6, max_size=6))),
    "quick stop bound holds": (
        quick_stop_bound_holds,
        (st.lists(st.floats(-1, 1), min_size=6, max_size=6), st.lists(st.floats(-1, 1), min_size=6, max_size=6))),
}  # fmt: skip
SCALES = st.sampled_from([1.0, 0.5, 0.25])
# These stream seconds of motion per example: `bench safety --margin-examples` sets how many.
STREAMING_PROPERTIES = ("braking margin keeps the arm inside", "chunked paces stay below the planning margin")


def hypothesis_test(name: str, examples: int):
    """The property as a hypothesis test of ``examples`` examples (no example database is written)."""
    prop, strategies = PROPERTIES[name]
    configured = settings(max_examples=examples, deadline=None, database=None,
                          suppress_health_check=list(HealthCheck))  # fmt: skip
    return configured(given(*strategies, SCALES)(prop))


def run_all(examples: int, margin_examples: int, out=print) -> int:
    """Run every property (the braking margin, which streams seconds of motion, with fewer examples); the
    number of properties that failed."""
    with tempfile.TemporaryDirectory(prefix="nova-uad-hypothesis-") as home:
        set_hypothesis_home_dir(home)  # hypothesis keeps its caches there, never in the current directory
        try:
            return _run_all(examples, margin_examples, out)
        finally:
            set_hypothesis_home_dir(None)


def _run_all(examples: int, margin_examples: int, out) -> int:
    failed = 0
    out(f"{'property':40s} {'examples':>9s} {'seconds':>8s}  result")
    for name in PROPERTIES:
        n = margin_examples if name in STREAMING_PROPERTIES else examples
        start = time.monotonic()
        try:
            hypothesis_test(name, n)()
            result = "passed"
        except Exception as exc:  # the falsifying example is printed by hypothesis above
            failed += 1
            result = f"FAILED: {exc}"
        out(f"{name:40s} {n:9d} {time.monotonic() - start:8.1f}  {result}")
    return failed

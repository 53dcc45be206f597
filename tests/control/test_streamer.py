"""Streamer properties: limits always held, smooth through a stream, holds end at rest."""

import numpy as np
import pytest

from app.control.streamer import ServoStreamer

LOWER = np.array([-6.23, -3.09, -2.74, -6.23, -6.23, -6.23])
UPPER = -LOWER
VMAX, AMAX, JMAX = np.full(6, 1.57), np.full(6, 4.0), np.full(6, 40.0)
DT, T_ACT = 0.008, 0.05
STEPS_PER_ACTION = round(T_ACT / DT)


def make(q0=None):
    s = ServoStreamer(LOWER, UPPER, VMAX, AMAX, JMAX, DT, T_ACT)
    s.reset(np.zeros(6) if q0 is None else q0)
    return s


def check_limits(q: np.ndarray) -> None:
    tol = 1e-6  # rounding of sampled positions
    assert np.all(q >= LOWER - tol) and np.all(q <= UPPER + tol)
    v = np.diff(q, axis=0) / DT
    a = np.diff(q, n=2, axis=0) / DT**2
    j = np.diff(q, n=3, axis=0) / DT**3
    assert np.all(np.abs(v) <= VMAX * (1 + 1e-6) + 1e-6)
    assert np.all(np.abs(a) <= AMAX * (1 + 1e-6) + 1e-4)
    assert np.all(np.abs(j) <= JMAX * (1 + 1e-6) + 1e-2)


def test_smooth_sine_stream_never_stops_between_targets():
    s = make()
    times = np.arange(0, 4.0, T_ACT)
    wave = 0.2 * np.sin(2 * np.pi * 0.5 * times)[:, None] * np.ones(6)  # peak acceleration 2 rad/s^2, within limits
    q0 = wave[0]
    s.reset(q0)
    speeds = []
    commands = [s.position]
    for i in range(len(times) - 1):
        s.set_target(wave[i + 1], wave[i + 2] if i + 2 < len(times) else None)
        for _ in range(STEPS_PER_ACTION):
            commands.append(s.step())
            speeds.append(np.abs(s.velocity[0]))
    check_limits(np.array(commands))
    speeds = np.array(speeds)
    velocity = np.diff(np.array(commands)[:, 0]) / DT
    # The joint reverses only at the sine's 4 turning points (t = 0.5, 1.5, 2.5, 3.5 s) ...
    signs = np.sign(velocity[np.abs(velocity) > 1e-3])
    assert np.count_nonzero(np.diff(signs)) == 4
    # ... and away from them it keeps moving through every target (phase lag allowed).
    t = np.arange(len(speeds)) * T_ACT / STEPS_PER_ACTION  # the sine's time: one action per segment
    moving = (np.abs(np.cos(np.pi * t)) > 0.7) & (t > 0.5)  # after the start from rest
    assert speeds[moving].min() > 0.3


def test_missing_next_action_decelerates_without_turning_back():
    s = make()
    s.set_target(np.full(6, 0.02), np.full(6, 0.04))  # expects to keep going
    for _ in range(STEPS_PER_ACTION):
        s.step()
    s.hold()  # the next action never comes
    last = s.position
    for _ in range(300):
        q = s.step()
        assert np.all(q >= last - 1e-12)  # monotone: no overshoot and return
        last = q
    assert s.at_rest


def test_non_finite_targets_are_refused_and_counted():
    s = make()
    assert not s.set_target(np.full(6, np.nan))
    assert s.rejected_targets == 1
    for _ in range(10):
        assert np.allclose(s.step(), 0.0)


def test_a_target_equal_to_the_start_pose_holds_there():
    """Regression: probing a plan must not make Ruckig sample an empty trajectory (all-zero commands)."""
    q0 = np.array([0.3, -0.4, -1.5, 0.2, 1.5, -0.1])
    s = make(q0)
    for _ in range(3):
        s.set_target(q0)
        for _ in range(STEPS_PER_ACTION):
            assert np.allclose(s.step(), q0)
    s.set_target(q0 + 0.02, q0 + 0.04)
    for _ in range(3 * STEPS_PER_ACTION):
        q = s.step()
    assert np.all(q > q0) and np.all(np.abs(q - q0) < 0.05)


def cruise(s, q, speed, actions):
    """Stream ``actions`` targets at ``speed`` rad/s on every joint, each with its following one known."""
    out = []
    for _ in range(actions):
        s.set_target(q + speed * T_ACT, q + 2 * speed * T_ACT)
        q = q + speed * T_ACT
        out += [s.step() for _ in range(STEPS_PER_ACTION)]
    return q, out


def test_a_following_action_known_mid_segment_passes_through_without_stretching_the_grid():
    speed = 0.2
    late, early = make(), make()
    q_late, _ = cruise(late, np.zeros(6), speed, 4)
    q_early, _ = cruise(early, np.zeros(6), speed, 4)
    target, after = q_late + speed * T_ACT, q_late + 2 * speed * T_ACT
    late.set_target(target)  # the tail is not there yet: planned towards a stop at the target
    early.set_target(target, after)  # the reference: the following action known from the start
    steps = [late.step() for _ in range(2)]
    assert late.set_following(after)  # the tail arrives during the segment
    steps += [late.step() for _ in range(STEPS_PER_ACTION - 2)]
    reference = [early.step() for _ in range(STEPS_PER_ACTION)]
    speed_late = np.abs(steps[-1] - steps[-2]) / DT
    speed_early = np.abs(reference[-1] - reference[-2]) / DT
    assert np.all(speed_late > 0.9 * speed_early), (speed_late, speed_early)
    # the segment still ends on the action grid: at the target when the next action is due
    assert np.allclose(late.position, early.position, atol=speed * DT)
    check_limits(np.array(steps))


def test_set_following_without_a_segment_is_refused():
    s = make()
    assert not s.set_following(np.full(6, 0.1))  # holding: nothing to pass through


def stream_chunk(motion, actions, tail_at_s=None, urgent=4, ticks=80):
    """Speeds (rad/s, per tick) and action start ticks of one chunk driven as the servo loop drives it:
    an action starts at the first tick at or after its due time on the T_act grid; with ``tail_at_s`` only
    the first ``urgent`` actions are known until then (UAD), the last of them pushed expecting a following
    one, which is handed over at the first tick after the tail lands."""
    q = [motion.tick()]
    starts, following_known, i, due = [], False, 0, 0.0
    for k in range(ticks):
        now = k * DT
        known = len(actions) if tail_at_s is None or now >= tail_at_s - 1e-9 else urgent
        if now >= due - 1e-9 and i < len(actions):
            following = actions[i + 1] if i + 1 < min(known, len(actions)) else None
            in_flight = following is None and i + 1 < len(actions)
            motion.push_action(actions[i], following, expect_following=in_flight)
            following_known, due, i = following is not None, due + T_ACT, i + 1
            starts.append(k)
        elif i > 0 and not following_known and i < known:
            motion.update_following(actions[i])
            following_known = True
        q.append(motion.tick())
    return np.linalg.norm(np.diff(np.array(q), axis=0), axis=1) / DT, starts


@pytest.mark.parametrize("direction", [1.0, -1.0])
@pytest.mark.parametrize("tail_at_s", [0.160, 0.184])
def test_the_tail_handed_over_late_in_the_last_urgent_action_keeps_vanillas_pace(direction, tail_at_s):
    """The sleeping model's chunk (1 mm per action in x) from the home pose, U = 4: the tail lands one or
    four ticks into action 3. Four ticks in, Ruckig's re-plan towards the tail's (0.3 mrad/s different)
    pass-through velocity was a detour of ~235 ms in one direction; the streamer planned a stop at action 3
    instead and the arm was 3.5% slower than vanilla's around action 4 (0.985 of vanilla at its start)."""
    from app.config import CONFIG_DIR, load_config
    from app.control.motion import MotionController

    cfg = load_config(CONFIG_DIR / "sim.yaml")
    home = np.array(cfg.robot.home_joints_rad)
    actions = np.zeros((10, 7))
    actions[:, 0] = direction * 0.001 * np.arange(1, 11)
    actions[:, 6] = 0.5
    speeds = {}
    for mode, tail in (("vanilla", None), ("uad", tail_at_s)):
        motion = MotionController(cfg)
        motion.reset(home)
        motion.start_chunk(home)
        speeds[mode], starts = stream_chunk(motion, actions, tail)
    around = slice(starts[3], starts[6])  # from action U-1 to U+2
    ratio = speeds["uad"][around] / speeds["vanilla"][around]
    assert np.all(np.abs(ratio - 1) < 0.005), np.round(ratio, 4)


def follow_on_the_tick_grid(s, targets, ticks_after=40):
    """Each target from the first servo tick at or after its time on the T_act grid (6 or 7 ticks apart at 8 ms and
    50 ms), planned to the next one's time, as the servo loop does; the commands sent."""
    commands, tick, due = [], 0, 0.0
    for i in range(1, len(targets)):
        while tick * DT < due - 1e-12:
            commands.append(s.step())
            tick += 1
        following = targets[i + 1] if i + 1 < len(targets) else None
        assert s.set_target(targets[i], following, duration_s=due + T_ACT - tick * DT)
        due += T_ACT
    commands += [s.step() for _ in range(ticks_after)]
    return np.array(commands)


def distance_to_path(points, path):
    """Each point's distance (joint space) to the polyline through ``path``."""
    a, b = path[:-1], path[1:]
    ab = b - a
    out = []
    for p in points:
        t = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-18), 0.0, 1.0)
        out.append(np.linalg.norm(a + t[:, None] * ab - p, axis=1).min())
    return np.array(out)


def test_an_accelerating_stream_on_the_tick_grid_passes_through_every_target_without_slowing():
    """A demonstration replayed: a minimum-jerk move sampled at 20 Hz (its speed changes every action) started on
    the 8 ms tick grid. Planned to pass each target towards the next one with a zero end acceleration over a whole
    T_act from a late tick, segment after segment found only detours against the jerk limit, stopped at targets it
    should pass, and left the path by millimetres."""
    duration, distance = 2.0, np.array([0.0, -0.35, 0.4, -0.08, 0.0, 0.2])
    s_grid = np.arange(0.0, duration + T_ACT / 2, T_ACT) / duration
    targets = np.outer(10 * s_grid**3 - 15 * s_grid**4 + 6 * s_grid**5, distance)
    s = make(targets[0])
    commands = follow_on_the_tick_grid(s, targets)
    check_limits(commands)
    assert distance_to_path(targets, commands).max() < 2e-4  # every target passed within 0.2 mrad (it was 3 mrad)
    speed = np.linalg.norm(np.diff(commands, axis=0), axis=1) / DT
    moving = slice(int(0.3 * len(targets) * STEPS_PER_ACTION), int(0.7 * len(targets) * STEPS_PER_ACTION))
    assert speed[moving].min() > 0.6 * speed.max()  # the profile's own 0.7 there: no slowing for a stop (was 0.36)
    assert s.at_rest and np.abs(commands[-1] - targets[-1]).max() < 1e-9

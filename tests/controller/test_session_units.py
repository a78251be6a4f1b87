"""The session's pure per-tick functions, and a short in-process session over MuJoCo."""

from __future__ import annotations

import math

import numpy as np
import pytest

from host.controller import mappings
from host.controller.filters import Butterworth, butter_sos, first_order_hold, sos_step
from host.controller.grasp import LoadCompensation
from host.experiments.session_report import goal_check, metrics, pearson, series
from host.operators.base import OperatorSample
from host.operators.dropout import OperatorDropout
from host.operators.scripted import PhaseDurations, ScriptedOperator, ScriptedParams
from host.session.config import SessionConfig
from host.session.loop import TeleopSession
from host.session.steps import (
    OperatorWatch,
    engage_update,
    finger_velocities,
    operator_status,
    pad_offset,
    squeeze_forces,
    thimble_frames,
)


def _sample(t: float, tips, seq: int = 0, valid=None) -> OperatorSample:
    tips = np.asarray(tips, float)
    return OperatorSample(t=t, fingertips=tips, fingertip_names=("thumb", "index"),
                          valid_mask=np.ones(2, bool) if valid is None else np.asarray(valid),
                          seq=seq, t_rx=t)


# ------------------------------------------------------------------ filters

@pytest.mark.parametrize("order", [1, 2, 3, 4, 6])
def test_butterworth_unit_dc_gain_and_stopband(order: int) -> None:
    fs, fc = 100.0, 2.0
    sos = butter_sos(order, fc, fs)
    assert sos.shape == ((order + 1) // 2, 6)
    lp = Butterworth(order, fc, fs, (1,))
    y = [lp(np.ones(1))[0] for _ in range(2000)]
    assert y[-1] == pytest.approx(1.0, abs=1e-9)  # unit DC gain
    # a 10 Hz sine (the tremor band) is attenuated like (fc/f)^order (bilinear: a bit more)
    lp.reset()
    t = np.arange(3000) / fs
    out = np.array([lp(np.array([math.sin(2 * math.pi * 10 * tk)]))[0] for tk in t])
    amp = np.max(np.abs(out[1000:]))
    assert amp < 1.2 * (fc / 10.0) ** order
    # the −3 dB point is at the cutoff
    lp.reset()
    out = np.array([lp(np.array([math.sin(2 * math.pi * fc * tk)]))[0] for tk in t])
    assert np.max(np.abs(out[1500:])) == pytest.approx(1 / math.sqrt(2), rel=0.03)


def test_butter_rejects_cutoff_above_nyquist() -> None:
    with pytest.raises(ValueError, match="cutoff"):
        butter_sos(2, 60.0, 100.0)


def test_sos_step_is_pure_and_works_on_arrays() -> None:
    sos = butter_sos(4, 2.0, 100.0)
    z = np.zeros((2, 2, 2, 3))
    x = np.ones((2, 3))
    y1, z1 = sos_step(sos, z, x)
    assert np.all(z == 0)  # the input state is not modified
    y2, _ = sos_step(sos, z, x)
    assert np.array_equal(y1, y2) and y1.shape == (2, 3) and not np.array_equal(z1, z)


# ------------------------------------------------------------------ per-tick functions

def test_finger_velocities() -> None:
    a = _sample(1.0, [[0, 0, 0], [0, 0.09, 0]], 0)
    b = _sample(1.01, [[0, 0, 0.001], [0, 0.089, 0.001]], 1)
    v = finger_velocities(a, b)
    assert v is not None and np.allclose(v, [[0, 0, 0.1], [0, -0.1, 0.1]])
    assert finger_velocities(None, b) is None
    assert finger_velocities(b, a) is None  # time going backwards
    bad = _sample(1.02, [[0, 0, 0], [np.nan, 0, 0]], 2)
    assert finger_velocities(b, bad) is None


def test_engage_hysteresis_and_hold() -> None:
    on, off, hold, dt = 5.0, 2.0, 0.3, 0.001
    eng, below = engage_update(False, 0.0, 4.9, dt, on, off, hold)
    assert not eng
    eng, below = engage_update(False, 0.0, 5.1, dt, on, off, hold)
    assert eng and below == 0.0
    eng, below = engage_update(eng, below, 3.0, dt, on, off, hold)  # between: stays engaged
    assert eng
    for _ in range(250):  # a 0.25 s dip below off: kept
        eng, below = engage_update(eng, below, 1.0, dt, on, off, hold)
    assert eng
    eng, below = engage_update(eng, below, 3.0, dt, on, off, hold)  # back above: timer resets
    assert eng and below == 0.0
    for _ in range(301):
        eng, below = engage_update(eng, below, 1.0, dt, on, off, hold)
    assert not eng
    assert engage_update(True, 0.0, math.nan, dt, on, off, hold) == (True, 0.0)


def test_squeeze_forces_sign() -> None:
    normals = np.array([[0.0, -1.0, 0.0], [0.0, 1.0, 0.0]])  # inward (robot 0 at +y)
    h_m = np.zeros((2, 6))
    h_m[0, :3] = [0.0, 12.0, -2.0]  # the object pushes robot 0 outward (+y), and down
    h_m[1, :3] = [0.0, -12.0, -2.0]
    assert np.allclose(squeeze_forces(h_m, normals), [12.0, 12.0])


def test_first_order_hold_clips_to_one_period() -> None:
    v, a = np.array([1.0, 0, 0]), np.array([10.0, 0, 0])
    assert first_order_hold(v, a, 0.005, 0.01)[0] == pytest.approx(1.05)
    assert first_order_hold(v, a, 0.5, 0.01)[0] == pytest.approx(1.1)
    assert first_order_hold(v, a, -1.0, 0.01)[0] == pytest.approx(1.0)


def test_thimble_frames_point_out_and_a_squeeze_is_level() -> None:
    tips = np.array([[0.45, -0.04, 0.1], [0.45, 0.05, 0.1]])
    R = thimble_frames(tips)
    for Ri in R:
        assert np.allclose(Ri.T @ Ri, np.eye(3), atol=1e-12)
        assert np.linalg.det(Ri) == pytest.approx(1.0)
    assert np.allclose(R[0][:, 2], [0, -1, 0]) and np.allclose(R[1][:, 2], [0, 1, 0])
    # a pure internal squeeze from the backward mapping renders level platforms, d = s_h k_t f
    h_r = np.zeros((1, 6))
    h_r[0, :3] = [0.0, 12.0, 0.0]  # robot 0 at +y: pushed outward (+y) by the object
    n_out = np.array([[0.0, 1.0, 0.0], [0.0, -1.0, 0.0]])
    bw = mappings.backward_mapping(np.zeros(6), h_r, n_out, tips)
    assert bw.sigma == pytest.approx(12.0)
    ft = np.einsum("mji,mj->mi", R, bw.forces)
    for f in ft:
        pose = mappings.thimble_mapping(f)
        assert pose.alpha == pytest.approx(0.0, abs=1e-9)
        assert pose.beta == pytest.approx(0.0, abs=1e-9)
        assert pose.d == pytest.approx(4.7 / 30 * 0.002 * 12.0, rel=1e-6)


def test_pad_offset_ramp() -> None:
    assert pad_offset(0.0, 5e-4, 1.0) == 0.0
    assert pad_offset(-1.0, 5e-4, 1.0) == 0.0
    assert pad_offset(0.5, 5e-4, 1.0) == pytest.approx(2.5e-4)
    assert pad_offset(12.0, 5e-4, 1.0) == pytest.approx(5e-4)


def test_operator_watchdog_counts_freezes() -> None:
    w = OperatorWatch()
    assert w.frozen
    s = _sample(0.0, [[0, 0, 0], [0, 0.09, 0]], 0)
    w, fresh = operator_status(w, s, 0.05, 0.1, 0.01)
    assert fresh and not w.frozen and w.freezes == 0
    w, fresh = operator_status(w, s, 0.2, 0.1, 0.01)  # stale
    assert not fresh and w.frozen and w.freezes == 1
    w, fresh = operator_status(w, s, 0.21, 0.1, 0.01)  # still stale: one freeze only
    assert w.freezes == 1 and w.frozen_time == pytest.approx(0.02)
    bad = _sample(0.3, [[0, 0, 0], [0, 0.09, 0]], 1, valid=[True, False])
    w, fresh = operator_status(OperatorWatch(frozen=False), bad, 0.3, 0.1, 0.01)
    assert not fresh and w.freezes == 1  # untracked freezes too
    w, fresh = operator_status(w, None, 0.3, 0.1, 0.01)
    assert not fresh


def test_operator_dropout_holds_the_last_sample() -> None:
    op = ScriptedOperator(ScriptedParams(tremor_rms_m=0.0), threaded=False)
    d = OperatorDropout(op, 0.5, 1.0)
    d.start()
    d.step(0.4)
    held = d.latest()
    d.step(0.7)
    assert d.latest() is held  # no new samples during the dropout
    d.step(1.2)
    assert d.latest().t == pytest.approx(1.2)
    assert d.phase == op.phase  # attributes are forwarded
    d.close()
    with pytest.raises(ValueError):
        OperatorDropout(op, 1.0, 1.0)


def test_load_compensation_tracks_unarmed_and_fades_in_and_out() -> None:
    """The session's load feed-forward (track_unarmed): the estimate follows h_c^m before it
    is armed, the feed-forward fades in over ramp_s once armed and out once disarmed."""
    lc = LoadCompensation(20.0, 0.1, track_unarmed=True)
    h = np.array([0.0, 0.0, -4.9, 0.0, 0.0, 0.0])
    for _ in range(1000):
        assert lc.step(h, 1e-3) is None  # not armed: nothing applied
    assert np.allclose(lc.h, h, atol=1e-6)  # ... but the estimate is current
    lc.arm()
    ff = [lc.step(h, 1e-3) for _ in range(100)]
    assert ff[0] is not None and ff[0][2] == pytest.approx(4.9 * 0.01, rel=1e-6)
    assert ff[-1] is not None and ff[-1][2] == pytest.approx(4.9, rel=1e-6)  # 0.1 s: all in
    lc.disarm()
    out = [lc.step(h, 1e-3) for _ in range(100)]
    assert out[-1] is None  # faded out after 0.1 s
    plain = LoadCompensation(20.0, 0.1)  # experiments: identifies only while armed
    plain.step(h, 1e-3)
    assert not plain.h.any()


def test_session_config_validation() -> None:
    SessionConfig()
    with pytest.raises(ValueError, match="operator_rate_hz"):
        SessionConfig(operator_rate_hz=300.0)  # not a divisor of 1 kHz
    with pytest.raises(ValueError, match="release_force_n"):
        SessionConfig(engage_force_n=2.0, release_force_n=3.0)
    with pytest.raises(ValueError, match="control_dt"):
        SessionConfig(control_dt=-1.0)
    for bad in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="squeeze_shape_n .*allowed: a finite number > 0"):
            SessionConfig(squeeze_shape_n=bad)


def test_pearson() -> None:
    a = np.arange(10.0)
    assert pearson(a, 2 * a + 1) == pytest.approx(1.0)
    assert math.isnan(pearson(a, np.ones(10)))
    b = a.copy()
    b[3] = np.nan
    assert pearson(a, b) == pytest.approx(1.0)


# ------------------------------------------------------------------ a short session in process

def test_short_session_without_thimbles_records_and_freezes(tmp_path) -> None:
    """Approach, close (open loop: no thimbles), a frozen operator, over the real MuJoCo team."""
    from host.recording.recorder import Recorder, read_recording
    from sim.team.mujoco_team import MujocoTeam
    from sim.team.scene import SceneConfig, build_scene

    team = MujocoTeam(build_scene(SceneConfig(n_robots=2, table_size=(0.6, 0.6))))
    params = ScriptedParams(durations=PhaseDurations(approach=0.3, close=0.8, lift=1.0,
                                                     carry=1.0, place=1.0, open=1.0))
    op = OperatorDropout(ScriptedOperator(params, threaded=False), 1.3, 1.7)
    cfg = SessionConfig(realtime=False, duration_s=2.0)
    path = tmp_path / "s.mcap"
    with Recorder(path) as rec:
        sess = TeleopSession(team, op, {}, cfg, recorder=rec)
        summary = sess.run()
    assert summary["t_end_s"] == pytest.approx(2.0, abs=2e-3)
    assert summary["operator_freezes"] == 1
    assert 0.25 <= summary["operator_frozen_time_s"] <= 0.45
    rec = read_recording(path)
    for ch in ("/operator", "/subtask/command", "/subtask/state", "/robots/state",
               "/robots/wrench", "/sim/object", "/session/info", "/session/summary",
               "/session/events"):
        assert ch in rec, ch
    st = rec["/subtask/state"]
    frozen = [m for t, m in st if 1.45 < t < 1.7]
    assert frozen and all(m["frozen"] for m in frozen)
    assert all(np.allclose(m["v_c_d"], 0) and np.allclose(m["v_r_d"], 0) for m in frozen)
    # the grasp is kept while frozen: the open-loop close squeezed the box before the dropout
    assert all(m["squeeze_mean"] > 5.0 for m in frozen)
    s = series(rec)
    m = metrics(s)
    assert m["object_dropped"] is False  # judged, and not dropped (None: not judged)
    assert set(goal_check({**m, "velocity_error_min": [0] * 3, "velocity_error_max": [0] * 3,
                           "internal_force_mean": 12.0, "internal_force_std": 0.0,
                           "feedback_correlation": 1.0, "place_error": 0.0})) >= {"no_drop"}


def test_replay_command_reproduces_the_report(tmp_path) -> None:
    """`thimble-host replay` on a session recording writes the figures and the same metrics."""
    import json

    from host.cli.main import main
    from host.experiments import session_report
    from host.recording.recorder import Recorder
    from sim.team.mujoco_team import MujocoTeam
    from sim.team.scene import SceneConfig, build_scene

    team = MujocoTeam(build_scene(SceneConfig(n_robots=2, table_size=(0.6, 0.6))))
    params = ScriptedParams(durations=PhaseDurations(approach=0.2, close=0.6, lift=0.6,
                                                     carry=0.3, place=0.3, open=0.3))
    path = tmp_path / "r.mcap"
    with Recorder(path) as rec:
        TeleopSession(team, ScriptedOperator(params, threaded=False), {},
                      SessionConfig(realtime=False, duration_s=1.0), recorder=rec).run()
    from host.recording.recorder import read_recording

    live = session_report.metrics(session_report.series(read_recording(path)))
    out = tmp_path / "replay"
    assert main(["replay", str(path), "--out", str(out)]) == 0
    got = json.loads((out / "r.json").read_text())
    assert (out / "r_velocity.png").stat().st_size > 10_000
    assert (out / "r_force.png").stat().st_size > 10_000
    assert got["velocity_error_max"] == pytest.approx(live["velocity_error_max"])
    assert got["object_dropped"] is False
    assert main(["replay", str(tmp_path / "missing.mcap")]) == 2  # usage: no such file

    # the recorded operator drives a new session (ReplayOperator, stepped on session time)
    from host.operators.replay import ReplayOperator

    team2 = MujocoTeam(build_scene(SceneConfig(n_robots=2, table_size=(0.6, 0.6))))
    summary = TeleopSession(team2, ReplayOperator(path), {},
                            SessionConfig(realtime=False, duration_s=0.8)).run()
    assert summary["t_end_s"] == pytest.approx(0.8, abs=2e-3)
    assert summary["operator_freezes"] == 0


def test_thimble_service_helpers(tmp_path) -> None:
    import tomllib

    from pi_thimble import config

    from host.session.thimble_services import (
        ThimbleServices,
        ThimbleSpec,
        free_port,
        parse_thimbles,
        service_toml,
    )

    assert parse_thimbles("thumb=1,index=2") == [("thumb", 1), ("index", 2)]
    assert parse_thimbles("none") == [] and parse_thimbles("") == []
    for bad in ("thumb", "thumb=x", "=3", "a=70000"):
        with pytest.raises(ValueError, match="NAME=ID"):
            parse_thimbles(bad)
    spec = ThimbleSpec("index", 2, free_port(), seed=7)
    text = service_toml(spec, tmp_path / "cal.json")
    raw = tomllib.loads(text)
    assert raw["links"][0]["listen"] == [f"tcp/127.0.0.1:{spec.port}"]
    assert raw["links"][0]["multicast_scouting"] is False
    cfg = config.loads(text)  # the device's own validation accepts it
    assert cfg.device.id == 2 and cfg.hardware.backend == "emulated"
    with pytest.raises(RuntimeError, match="unique"):
        ThimbleServices([ThimbleSpec("a", 1), ThimbleSpec("a", 2)])


def test_pacing_makes_up_jitter_and_not_stalls() -> None:
    from host.session.steps import pace

    assert pace(-0.004, 0.01) == (0.004, 0.0)  # ahead: sleep
    assert pace(0.006, 0.01) == (0.0, 0.0)  # jitter: the next periods make it up
    assert pace(0.0, 0.01) == (0.0, 0.0)
    assert pace(0.03, 0.01) == (0.0, 0.03)  # a stall: the whole lag, not made up
    assert pace(0.005, 0.0) == (0.0, 0.005)  # no jitter budget: every lag is a stall


def test_busy_figures_of_the_pacing_periods() -> None:
    from host.session.histogram import DurationHistogram
    from host.session.steps import busy_figures

    h = DurationHistogram()
    for v in (0.002, 0.004, 0.006, 0.008):
        h.add(v)
    b = busy_figures(h, 0.01)
    assert b["duty"] == 0.5 and b["max_ms"] == 8.0 and b["periods"] == 4
    assert b["p50_ms"] == pytest.approx(5.0, rel=0.01) and b["period_ms"] == 10.0
    assert busy_figures(DurationHistogram(), 0.01)["periods"] == 0


def test_duration_histogram_matches_numpy_within_its_resolution_in_constant_memory() -> None:
    from host.session.histogram import DurationHistogram

    rng = np.random.default_rng(3)
    x = np.concatenate([rng.lognormal(np.log(2e-3), 0.6, 20000), [0.0, 0.0, 0.25]])
    h = DurationHistogram()
    size = len(h.counts)
    for v in x:
        h.add(float(v))
    assert len(h.counts) == size  # constant memory, however long the run
    assert h.count == x.size and h.max == x.max()
    assert h.mean() == pytest.approx(float(x.mean()), rel=1e-9)
    for q in (1, 50, 90, 99, 99.9):
        assert h.percentile(q) == pytest.approx(float(np.percentile(x, q)), rel=0.011), q
    assert h.percentile(100) == 0.25 and h.percentile(0) == 0.0
    assert math.isnan(DurationHistogram().percentile(50))  # nothing counted: no figure


def test_an_asked_duration_beats_the_hard_stop_which_ends_a_session_without_one() -> None:
    """``duration_s`` runs that long even past ``max_duration_s`` (`run --duration 318` once
    stopped at the 120 s hard stop); without a duration the hard stop ends an operator that
    never says it is done."""
    from sim.team.mujoco_team import MujocoTeam
    from sim.team.scene import SceneConfig, build_scene

    params = ScriptedParams(durations=PhaseDurations(approach=5.0, close=5.0, lift=5.0,
                                                     carry=5.0, place=5.0, open=5.0))
    for cfg, t_end in ((SessionConfig(realtime=False, duration_s=0.4, max_duration_s=0.2), 0.4),
                       (SessionConfig(realtime=False, max_duration_s=0.2), 0.2)):
        team = MujocoTeam(build_scene(SceneConfig(n_robots=2, table_size=(0.6, 0.6))))
        summary = TeleopSession(team, ScriptedOperator(params, threaded=False), {}, cfg).run()
        assert summary["t_end_s"] == pytest.approx(t_end, abs=2e-3), cfg

"""Renderer: a tiny MP4 decodes back with the right frames, size and codec; the GL probe's
failure path gives one line naming every backend tried."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from gl_helpers import gl_backend_or_skip

from starship_mj import gl_backend
from starship_mj.errors import RenderBackendError
from starship_mj.render import (
    FlightRecord,
    RenderSettings,
    frame_times,
    render_flight,
    synthetic_flight,
)

NOT_BLANK_STD = 5.0  # grey levels; a blank (single-colour) frame has std ~0, ours ~40
FRAMES_DIFFER_MEAN = 1.0  # mean |difference| between first and last frame, grey levels
WIDTH, HEIGHT, FPS = 160, 90, 30.0
# Mean |difference| (grey levels) a re-plan's trail 30 m off the reference makes at 320 x 180
# (measured 0.83-1.07: two lines change in 57600 pixels); before it takes effect the frames are
# identical (0).
REPLAN_VISIBLE_MEAN = 0.3


@pytest.fixture(scope="module")
def backend() -> str:
    """The working GL backend, or skip (fail when STARSHIP_MJ_REQUIRE_GL=1, as in CI)."""
    return gl_backend_or_skip()


def _short_flight() -> FlightRecord:
    full = synthetic_flight(duration_s=9.0)
    # A dozen frames at 30 fps around the flip: samples 3.0 .. 3.4 s.
    sel = (full.time_s >= 3.0 - 1e-9) & (full.time_s <= 3.0 + 11 / FPS + 1e-9)
    return FlightRecord(
        time_s=full.time_s[sel] - full.time_s[sel][0],
        qpos=full.qpos[sel],
        throttle=full.throttle[sel],
        gimbal_rad=full.gimbal_rad[sel],
        reference_qpos=full.reference_qpos,
        reference_time_s=full.reference_time_s,
    )


def test_frame_times_on_timestep_grid() -> None:
    times, period = frame_times(0.0, 1.0, 30.0, 1.0 / 600.0)
    assert period == pytest.approx(1.0 / 30.0, rel=1e-12) and len(times) == 31
    steps = times / (1.0 / 600.0)
    np.testing.assert_allclose(steps, np.round(steps), atol=1e-6)
    _, period_1ms = frame_times(0.0, 1.0, 30.0, 0.002)  # 1/30 is not a multiple of 2 ms
    assert period_1ms == pytest.approx(0.034)  # effective 29.4 fps


def test_tiny_render_decodes(backend: str, tmp_path) -> None:
    import imageio.v2 as imageio
    import imageio_ffmpeg

    flight = _short_flight()
    out = tmp_path / "tiny.mp4"
    settings = RenderSettings(
        width=WIDTH, height=HEIGHT, fps=FPS, quality="fast", progress=False, hold_s=0.0
    )
    result = render_flight(flight, out, settings)
    assert result.backend == backend
    assert result.frames == 12 and result.fps == pytest.approx(FPS)
    assert out.is_file() and result.poster_path.is_file()
    assert result.poster_path.name == "tiny_poster.png"
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary left

    reader = imageio.get_reader(str(out))
    try:
        meta = reader.get_meta_data()
        frames = [np.asarray(f) for f in reader]
    finally:
        reader.close()
    assert meta["codec"].startswith("h264")
    assert len(frames) == 12
    assert frames[0].shape == (HEIGHT, WIDTH, 3)
    assert all(f.std() > NOT_BLANK_STD for f in frames)
    diff = np.abs(frames[0].astype(float) - frames[-1].astype(float)).mean()
    assert diff > FRAMES_DIFFER_MEAN
    n_frames, _ = imageio_ffmpeg.count_frames_and_secs(str(out))
    assert n_frames == 12


def test_a_failed_render_leaves_nothing_and_keeps_the_previous_video(
    backend: str, tmp_path, monkeypatch
) -> None:
    from starship_mj import render

    out = tmp_path / "tiny.mp4"
    out.write_bytes(b"previous video")

    def failing_encode(*args, **kwargs):  # type: ignore[no-untyped-def]
        args[5].write_bytes(b"half a video")  # tmp_mp4, as _encode receives it
        raise RuntimeError("encoder died")

    monkeypatch.setattr(render, "_encode", failing_encode)
    settings = RenderSettings(width=WIDTH, height=HEIGHT, fps=FPS, progress=False, hold_s=0.0)
    with pytest.raises(RuntimeError, match="encoder died"):
        render_flight(_short_flight(), out, settings)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tiny.mp4"]
    assert out.read_bytes() == b"previous video"


def test_the_picture_shows_the_flown_vehicle(backend: str, tmp_path) -> None:
    """The same record flown by a 60 m vehicle renders another poster than the seed's 50 m one
    (the scene is built from FlightRecord.vehicle), while rendering the seed's again gives the
    same poster bit for bit (the difference is not noise)."""
    from PIL import Image

    from starship_mj.scenario import Vehicle

    settings = RenderSettings(
        width=WIDTH, height=HEIGHT, fps=FPS, quality="fast", progress=False, hold_s=0.0
    )
    seed = _short_flight()
    longer = dataclasses.replace(seed, vehicle=Vehicle(length_m=60.0, cm_to_gimbal_m=24.0))
    posters = {}
    for name, flight in (("seed", seed), ("seed_again", seed), ("long", longer)):
        path = render_flight(flight, tmp_path / f"{name}.mp4", settings).poster_path
        posters[name] = np.asarray(Image.open(path))
    np.testing.assert_array_equal(posters["seed_again"], posters["seed"])
    assert not np.array_equal(posters["long"], posters["seed"])


def test_render_rejects_odd_size(tmp_path) -> None:
    with pytest.raises(ValueError, match="even"):
        render_flight(_short_flight(), tmp_path / "x.mp4", RenderSettings(width=161, height=90))
    assert not list(tmp_path.iterdir())


def test_probe_failure_is_one_line_naming_both(monkeypatch) -> None:
    gl_backend.reset_cache()
    monkeypatch.setattr(gl_backend, "probe_backend", lambda name, **_: f"{name} is broken")
    try:
        with pytest.raises(RenderBackendError) as info:
            gl_backend.select_backend()
    finally:
        gl_backend.reset_cache()
    msg = str(info.value)
    assert "\n" not in msg
    assert "egl" in msg and "osmesa" in msg
    assert "libegl1" in msg and "libosmesa6" in msg
    assert info.value.exit_code == 5


def test_probe_bogus_backend_fails_in_subprocess() -> None:
    reason = gl_backend.probe_backend("bogus_backend")
    assert reason is not None and "\n" not in reason


def test_flight_record_validates_shapes() -> None:
    with pytest.raises(ValueError, match="qpos"):
        FlightRecord(
            time_s=np.arange(3.0),
            qpos=np.zeros((3, 2)),
            throttle=np.zeros(3),
            gimbal_rad=np.zeros(3),
        )
    with pytest.raises(ValueError, match="increasing"):
        FlightRecord(
            time_s=np.zeros(3), qpos=np.zeros((3, 3)), throttle=np.zeros(3), gimbal_rad=np.zeros(3)
        )


def test_a_replan_is_drawn_from_when_it_took_effect(backend: str, tmp_path) -> None:
    """An MPC's re-plan (a PlanTrail) changes the frames from its effect time on and no frame
    before it: the same record rendered with and without it, frame by frame."""
    import imageio.v2 as imageio

    from starship_mj.render import PlanTrail

    flight = _short_flight()
    effect_s = 0.2  # frame 6 of 12 at 30 fps
    moved = flight.reference_qpos + np.array([30.0, 0.0, 0.0])  # 30 m north of the reference
    replanned = dataclasses.replace(flight, plans=(PlanTrail(effect_s, moved),))
    settings = RenderSettings(
        width=320, height=180, fps=FPS, quality="fast", progress=False, hold_s=0.0
    )
    frames = {}
    for name, record in (("reference", flight), ("replanned", replanned)):
        out = tmp_path / f"{name}.mp4"
        render_flight(record, out, settings)
        reader = imageio.get_reader(str(out))
        try:
            frames[name] = [np.asarray(f).astype(float) for f in reader]
        finally:
            reader.close()
    times = np.arange(len(frames["reference"])) / FPS
    before = [k for k, t in enumerate(times) if t < effect_s - 1e-9]
    after = [k for k, t in enumerate(times) if t >= effect_s - 1e-9]
    assert before and after
    # Frames before the re-plan: identical pixels up to the codec (the encoder's P-frames see
    # only earlier frames, so they are bit for bit the same too).
    for k in before:
        np.testing.assert_array_equal(frames["replanned"][k], frames["reference"][k])
    for k in after:
        diff = np.abs(frames["replanned"][k] - frames["reference"][k]).mean()
        assert diff > REPLAN_VISIBLE_MEAN


def test_plans_must_be_in_order_and_shaped() -> None:
    from starship_mj.render import PlanTrail

    flight = _short_flight()
    trail = PlanTrail(0.1, flight.reference_qpos)
    with pytest.raises(ValueError, match="order of effect_s"):
        dataclasses.replace(flight, plans=(PlanTrail(0.2, trail.qpos), trail))
    with pytest.raises(ValueError, match=r"finite \(m, 3\)"):
        dataclasses.replace(flight, plans=(PlanTrail(0.1, np.zeros((4, 2))),))


# A re-plan's trail starts where the vehicle was when it was solved: the flown pose at that
# control instant (no sensors: the controller saw the true state), up to float printing.
TRAIL_START_M = 1e-9


def test_render_mode_mpc_draws_each_adopted_replan(seed_solution) -> None:
    """``render --mode mpc``'s trails (commands/render.plan_trails) come from the controller's
    plan history: one per adopted re-plan, in flight order, each starting at the flown pose of
    the instant it was solved from."""
    from starship_mj.commands.render import flight_record, plan_trails
    from starship_mj.guidance import make_controller
    from starship_mj.sim.replay import fly

    reference, scenario = seed_solution.trajectory.base(), seed_solution.scenario
    # The budget's latency: with the measured one a loaded machine may adopt no re-plan at all.
    scenario = dataclasses.replace(
        scenario, mpc=dataclasses.replace(scenario.mpc, latency="budget")
    )
    controller = make_controller("mpc", reference, scenario)
    flight = fly(reference, scenario, "mpc", controller=controller)
    history = controller.plan_history
    trails = plan_trails(history)
    assert len(trails) == controller.summary()["replan"]["adopted"] > 0
    assert [t.effect_s for t in trails] == sorted(t.effect_s for t in trails)
    record = flight_record(flight, reference, scenario.vehicle, plans=trails)
    assert record.plans == trails
    for plan, trail in zip(history, trails, strict=True):
        assert trail.effect_s >= plan.solved_at_s
        k = int(np.argmin(np.abs(record.time_s - plan.solved_at_s)))
        assert abs(record.time_s[k] - plan.solved_at_s) < 1e-9  # a control instant is a step
        np.testing.assert_allclose(trail.qpos[0], record.qpos[k], rtol=0, atol=TRAIL_START_M)

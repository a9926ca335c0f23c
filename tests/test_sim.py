"""Tests for connav.world.sim.IndoorSim on the tiny scene (and briefly on house 0): reset,
motion in the robot frame, collisions, the start-frame pose, the ideal detector, and
determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest

from conftest import World, box_mesh, tiny_scene
from connav.config import RobotConfig
from connav.errors import ConnavError
from connav.geometry import SE2
from connav.world.navgrid import NavGrid
from connav.world.render import Renderer
from connav.world.scene import SceneObject
from connav.world.sim import ACTIONS, IndoorSim, Observation, RenderCache

STEP = 0.25  # RobotConfig.step_m


def sim_of(world: World) -> IndoorSim:
    return IndoorSim(world.scene, world.config, world.renderer, world.nav)


def fresh_sim() -> IndoorSim:
    """A simulator sharing nothing with the session fixtures."""
    return IndoorSim(tiny_scene())


def assert_pose(p: SE2, x: float, y: float, yaw_deg: float, tol: float = 1e-9) -> None:
    assert p.x_m == pytest.approx(x, abs=tol) and p.y_m == pytest.approx(y, abs=tol), p
    assert abs(math.remainder(p.yaw_rad - math.radians(yaw_deg), 2 * math.pi)) < 1e-9, p


# ---------------------------------------------------------------- reset


def test_reset_observes_from_the_start(tiny: World) -> None:
    sim = sim_of(tiny)
    start = SE2(2.05, 2.55, math.radians(90))
    obs = sim.reset(start)
    cam = tiny.config.camera
    assert obs.rgb.shape == (cam.height_px, cam.width_px, 3) and obs.rgb.dtype == np.uint8
    assert obs.depth_m.shape == (cam.height_px, cam.width_px)
    assert obs.depth_m.dtype == np.float32
    assert not obs.collided
    assert_pose(obs.pose, 0.0, 0.0, 0.0)
    assert sim.true_pose_world() == start
    view = tiny.renderer.render(start, cam)
    np.testing.assert_array_equal(obs.rgb, view.rgb)
    np.testing.assert_array_equal(obs.depth_m, view.depth_m)
    # observe() does not move.
    again = sim.observe()
    np.testing.assert_array_equal(again.rgb, obs.rgb)
    assert again.pose == obs.pose and sim.true_pose_world() == start


@pytest.mark.parametrize(
    ("pose", "message"),
    [
        (SE2(-3.0, 2.0), "outside the house"),
        (SE2(0.05, 2.05), "inside a wall or object"),
        (SE2(3.05, 1.05), "inside a wall or object"),  # the pillar
        (SE2(0.25, 2.05), "not on free floor"),  # 0.15 m from the west wall
        (SE2(3.95, 1.05), "not on free floor"),  # next to the zero-thickness partition
    ],
)
def test_reset_refuses_non_traversable_poses(tiny: World, pose: SE2, message: str) -> None:
    sim = sim_of(tiny)
    with pytest.raises(ConnavError, match=message):
        sim.reset(pose)
    with pytest.raises(ConnavError, match="has not been reset"):
        sim.true_pose_world()


def test_step_before_reset(tiny: World) -> None:
    with pytest.raises(ConnavError, match="has not been reset"):
        sim_of(tiny).step("forward")


# ---------------------------------------------------------------- motion


def test_translations_and_turns_in_the_robot_frame(tiny: World) -> None:
    sim = sim_of(tiny)
    x0, y0 = 2.05, 2.55
    sim.reset(SE2(x0, y0, math.radians(90)))  # facing +y
    c, s = math.cos(math.radians(45)), math.sin(math.radians(45))
    # (action, world pose after it, own-frame pose after it); own = R(-90°)·(world - start).
    plan = [
        ("forward", (x0, y0 + 0.25, 90), (0.25, 0.0, 0)),
        ("turn_left", (x0, y0 + 0.25, 135), (0.25, 0.0, 45)),
        # Heading 135° in the world: forward is (-c, s) · 0.25.
        ("forward", (x0 - 0.25 * c, y0 + 0.25 + 0.25 * s, 135), (0.25 + 0.25 * c, 0.25 * s, 45)),
        # left = heading + 90°: 225° in the world, (-c, -s) · 0.25; 135° in the own frame.
        ("left", (x0 - 0.5 * c, y0 + 0.25, 135), (0.25, 0.5 * s, 45)),
        ("backward", (x0 - 0.25 * c, y0 + 0.25 - 0.25 * s, 135), (0.25 - 0.25 * c, 0.25 * s, 45)),
        # right = heading - 90°: 45° in the world, (c, s) · 0.25; -45° in the own frame.
        ("right", (x0, y0 + 0.25, 135), (0.25, 0.0, 45)),
        ("turn_right", (x0, y0 + 0.25, 90), (0.25, 0.0, 0)),
        ("turn_right", (x0, y0 + 0.25, 45), (0.25, 0.0, -45)),
    ]
    for action, world, own in plan:
        obs = sim.step(action)
        assert not obs.collided, action
        assert_pose(sim.true_pose_world(), *world)
        assert_pose(obs.pose, *own)


def test_eight_turns_come_back(tiny: World) -> None:
    sim = sim_of(tiny)
    start = SE2(2.05, 2.55, 0.3)
    first = sim.reset(start)
    for k in range(1, 9):
        obs = sim.step("turn_left")
        assert_pose(sim.true_pose_world(), 2.05, 2.55, math.degrees(0.3) + 45 * k)
    assert_pose(obs.pose, 0.0, 0.0, 0.0)
    np.testing.assert_array_equal(obs.depth_m, first.depth_m)
    for _ in range(3):
        sim.step("turn_right")
    assert_pose(sim.true_pose_world(), 2.05, 2.55, math.degrees(0.3) - 135)


def test_forward_then_backward_restores_the_view(tiny: World) -> None:
    sim = sim_of(tiny)
    first = sim.reset(SE2(2.05, 2.05, 1.0))
    sim.step("forward")
    back = sim.step("backward")
    assert_pose(back.pose, 0.0, 0.0, 0.0, tol=1e-12)
    np.testing.assert_allclose(back.depth_m, first.depth_m, atol=1e-5)


def test_depth_follows_the_motion(tiny: World) -> None:
    """Facing the west wall from 2.35 m: after one step forward, wall pixels' z-depth scales by
    (2.35 - 0.25) / 2.35 while floor pixels' does not change (it depends on height only)."""
    sim = sim_of(tiny)
    before = sim.reset(SE2(2.45, 2.05, math.pi)).depth_m
    after = sim.step("forward").depth_m
    assert np.all(before > 0)
    ratio = after / before
    wall = np.abs(ratio - (2.35 - STEP) / 2.35) < 1e-4
    floor = np.abs(ratio - 1.0) < 1e-4
    # Only the rows where the foot of the wall moves down the image are neither.
    odd_rows = np.nonzero(~(wall | floor).all(axis=1))[0]
    assert len(odd_rows) <= 6 and np.ptp(odd_rows) <= 6
    assert wall[:20].all() and floor[-20:].all()  # top rows see the wall, bottom the floor
    assert wall.sum() > 2000 and floor.sum() > 2000


@pytest.mark.parametrize(
    ("start", "action"),
    [
        (SE2(2.05, 0.45, 0.0), "right"),  # 0.25 m towards the south wall (0.35 m away)
        (SE2(2.05, 0.45, -math.pi / 2), "forward"),
        (SE2(3.75, 1.05, 0.0), "forward"),  # onto the zero-thickness partition
        (SE2(4.35, 1.05, math.pi), "forward"),  # the same from the other side
        (SE2(2.65, 1.05, math.pi), "backward"),  # to 2.90, into the pillar
    ],
)
def test_moving_into_a_wall_is_refused(tiny: World, start: SE2, action: str) -> None:
    sim = sim_of(tiny)
    first = sim.reset(start)
    obs = sim.step(action)
    assert obs.collided
    assert sim.true_pose_world() == start
    assert obs.pose == first.pose
    np.testing.assert_array_equal(obs.rgb, first.rgb)
    # The next step is judged afresh.
    assert not sim.step("turn_left").collided


def test_a_free_step_next_to_a_wall(tiny: World) -> None:
    sim = sim_of(tiny)
    sim.reset(SE2(3.45, 1.05, 0.0))
    assert not sim.step("forward").collided  # to 3.70: still 0.33 m from the partition
    assert_pose(sim.true_pose_world(), 3.70, 1.05, 0.0)
    assert sim.step("forward").collided  # 3.95 is 0.08 m from it
    assert_pose(sim.true_pose_world(), 3.70, 1.05, 0.0)


def test_the_robot_disc_stays_off_obstacles(tiny: World) -> None:
    sim = sim_of(tiny)
    sim.reset(SE2(2.54, 1.05, math.pi))
    obs = sim.step("backward")  # to x = 2.79, 0.16 m from the pillar's face at 2.95
    clearance = 2.95 - sim.true_pose_world().x_m
    assert obs.collided or clearance >= tiny.config.robot.radius_m


def test_unknown_action(tiny: World) -> None:
    sim = sim_of(tiny)
    start = SE2(2.05, 2.55, 0.0)
    sim.reset(start)
    with pytest.raises(ConnavError, match=r"unknown action 'jump' \(known: forward, backward"):
        sim.step("jump")
    assert sim.true_pose_world() == start
    assert set(ACTIONS) == {"forward", "backward", "left", "right", "turn_left", "turn_right"}


# ---------------------------------------------------------------- detector


@pytest.mark.parametrize(
    ("pose", "seen"),
    [
        (SE2(1.75, 1.05, 0.0), True),  # facing the pillar, 1.2 m from its face
        (SE2(1.40, 1.05, 0.0), True),  # 1.55 m: inside the 1.6 m range
        (SE2(1.30, 1.05, 0.0), False),  # 1.65 m
        (SE2(0.95, 1.05, 0.0), False),  # 2.0 m
        (SE2(1.75, 1.05, math.radians(-15)), True),  # 15° to the left: inside ±20°
        (SE2(1.75, 1.05, math.radians(15)), True),
        (SE2(1.75, 1.05, math.radians(-50)), False),  # 50°: 30° outside the FOV
        (SE2(1.75, 1.05, math.radians(50)), False),
        (SE2(1.75, 1.05, math.pi), False),  # facing away
        (SE2(4.65, 1.05, math.pi), False),  # 1.5 m, but behind the partition
    ],
)
def test_target_detected(tiny: World, pose: SE2, seen: bool) -> None:
    sim = sim_of(tiny)
    sim.reset(pose)
    assert sim.target_detected(2) is seen
    assert sim.target_detected(1) is False  # the table is far from all of these
    assert sim.target_detected(99) is False


def test_partition_is_what_hides_the_pillar() -> None:
    scene = tiny_scene()
    del scene.meshes["partition"]
    sim = IndoorSim(scene)
    sim.reset(SE2(4.65, 1.05, math.pi))
    assert sim.target_detected(2)


def test_range_is_horizontal_distance() -> None:
    """A 0.2 m tall box 1.55 m ahead: every ray that meets it is longer than 1.6 m (it looks
    down from 0.75 m), but its horizontal distance is within range."""
    scene = tiny_scene()
    lo, hi = (6.0, 1.5, 0.0), (6.3, 1.8, 0.2)
    scene.meshes["obj0003_low"] = box_mesh(lo, hi)
    scene.objects.append(SceneObject(3, "low box", "box", 6.15, 1.65, 0.0, 0.0, lo, hi))
    renderer = Renderer(scene)
    sim = IndoorSim(scene, renderer=renderer, nav=NavGrid.from_scene(scene, RobotConfig(), 0.1))
    sim.reset(SE2(6.0 - 1.55, 1.65, 0.0))
    assert sim.target_detected(3)
    assert math.hypot(1.55, 0.75 - 0.2) > 1.6
    sim.reset(SE2(6.0 - 1.65, 1.65, 0.0))
    assert not sim.target_detected(3)


def _fan_detects(sim: IndoorSim, target_id: int) -> bool:
    """The detector without its range pre-check: cast the whole fan (an independent route)."""
    from connav.world.sim import detector_fan

    pose = sim.true_pose_world()
    cam = sim.config.camera
    c, s = math.cos(pose.yaw_rad), math.sin(pose.yaw_rad)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    dirs = (detector_fan(sim.config) @ rot.T).astype(np.float32)
    eye = np.tile(np.array([pose.x_m, pose.y_m, cam.height_m], dtype=np.float32), (len(dirs), 1))
    hits = sim.renderer.cast(eye, dirs)
    obj = np.where(hits.hit, sim.renderer.face_object[np.maximum(hits.face, 0)], -1)
    horizontal = hits.distance_m * np.hypot(dirs[:, 0], dirs[:, 1])
    return bool(np.any((obj == target_id) & (horizontal <= sim.config.detector.range_m)))


def test_range_precheck_never_changes_the_detector(house: World) -> None:
    """Poses all round targets, near and far: the pre-check skips the fan only where the fan
    could not fire."""
    sim = sim_of(house)
    rng = np.random.default_rng(4)
    seen = 0
    for obj in house.scene.targets[:6]:
        c = obj.centre[:2]
        for _ in range(40):
            r, a = rng.uniform(0.3, 2.5), rng.uniform(-math.pi, math.pi)
            xy = c + r * np.array([math.cos(a), math.sin(a)])
            if not house.nav.is_traversable(xy[None])[0]:
                continue
            # Facing the target give or take 30°, so that about half the poses see it.
            yaw = math.atan2(c[1] - xy[1], c[0] - xy[0]) + rng.uniform(-0.5, 0.5)
            sim.reset(SE2(float(xy[0]), float(xy[1]), yaw))
            want = _fan_detects(sim, obj.id)
            assert sim.target_detected(obj.id) is want
            seen += want
    assert seen >= 10  # the check compared detections, not only misses


# ---------------------------------------------------------------- depth-only observations


def test_depth_only_step_matches_the_full_render(house: World) -> None:
    sim = sim_of(house)
    cam = house.config.camera
    sim.reset(house.nav.sample_free_pose(np.random.default_rng(2)))
    for action in ("turn_left", "forward", "turn_right"):
        obs = sim.step(action, rgb=False, depth_stride=2)
        full = house.renderer.render(sim.true_pose_world(), cam)
        assert obs.rgb is None
        assert obs.depth_m.shape == (cam.height_px, cam.width_px)
        np.testing.assert_array_equal(obs.depth_m[::2, ::2], full.depth_m[::2, ::2])
        assert np.isnan(obs.depth_m[1::2]).all() and np.isnan(obs.depth_m[:, 1::2]).all()
    # Stride 1 measures every pixel, as the full render does.
    np.testing.assert_array_equal(
        house.renderer.depth(sim.true_pose_world(), cam, 1),
        house.renderer.render(sim.true_pose_world(), cam).depth_m,
    )


@pytest.mark.parametrize("stride", [0, -1, 1.5, True])
def test_depth_stride_must_be_a_positive_integer(house: World, stride: object) -> None:
    with pytest.raises(ValueError, match="stride"):
        house.renderer.depth(SE2(0.0, 0.0, 0.0), house.config.camera, stride)  # type: ignore[arg-type]


# ---------------------------------------------------------------- determinism

ROLLOUT = [
    "forward",
    "turn_left",
    "forward",
    "forward",
    "left",
    "turn_right",
    "backward",
    "right",
    "forward",
    "turn_right",
    "turn_right",
    "forward",
    "forward",
    "forward",
]


def rollout(sim: IndoorSim, seed: int) -> list[Observation]:
    start = sim.nav.sample_free_pose(np.random.default_rng(seed))
    return [sim.reset(start)] + [sim.step(a) for a in ROLLOUT]


def test_same_seed_rollouts_are_identical() -> None:
    a, b = rollout(fresh_sim(), 5), rollout(fresh_sim(), 5)
    assert len(a) == len(b) == len(ROLLOUT) + 1
    for oa, ob in zip(a, b):
        assert oa.rgb.tobytes() == ob.rgb.tobytes()
        assert oa.depth_m.tobytes() == ob.depth_m.tobytes()
        assert oa.pose == ob.pose and oa.collided == ob.collided
    # The rollout moved the robot (the check above is not of a robot standing still).
    assert a[-1].pose != a[0].pose
    assert len({o.rgb.tobytes() for o in a}) > 5


def test_rollout_in_the_house(house: World) -> None:
    sim = sim_of(house)
    obs = rollout(sim, 1)
    start = house.nav.sample_free_pose(np.random.default_rng(1))
    own = start.inverse() @ sim.true_pose_world()
    assert_pose(obs[-1].pose, own.x_m, own.y_m, math.degrees(own.yaw_rad), tol=1e-9)
    assert house.nav.is_traversable(sim.true_pose_world().xy[None])[0]
    assert sum(not o.collided for o in obs[1:]) >= 1
    again = rollout(sim_of(house), 1)
    for oa, ob in zip(obs, again):
        assert oa.rgb.tobytes() == ob.rgb.tobytes() and oa.pose == ob.pose


def test_the_true_pose_of_a_scaled_lossy_view_is_found(tiny: World) -> None:
    """The synthetic localiser's ground truth finds the view a student sent as a small WebP
    or JPEG (compared at the query's size), and no pose for an image of nothing it rendered."""
    from connav.transfer.images import ImageEncoding, decode_image

    sim = sim_of(tiny)
    start = SE2(2.05, 2.55, math.radians(90))
    first = sim.reset(start)
    sim.step("turn_left")
    turned = sim.true_pose_world()
    for enc in (ImageEncoding(75, None, "webp"), ImageEncoding(50, 64, "jpeg"), ImageEncoding()):
        got = sim.true_pose_of_view(decode_image(enc.encode(first.rgb)))
        assert got == start, enc
    now = sim.observe().rgb
    assert sim.true_pose_of_view(decode_image(ImageEncoding(75, 48, "webp").encode(now))) == turned
    noise = np.random.default_rng(0).integers(0, 256, size=(64, 64, 3), dtype=np.uint8)
    assert sim.true_pose_of_view(noise) is None


def test_the_true_pose_of_a_textured_lossy_view_is_found(house: World) -> None:
    """A textured view of house 0 (a student's start, looking into a furnished corner) whose
    pixels a JPEG 90 or WebP 75 round trip moves by more than 8 grey levels on average: its
    true pose is still found (the block means agree), for each view of the look-around."""
    from connav.transfer.images import ImageEncoding, decode_image

    sim = sim_of(house)
    start = SE2(15.25, 0.95, math.radians(90))
    views = [sim.reset(start)]
    poses = [sim.true_pose_world()]
    for _ in range(7):
        views.append(sim.step("turn_left"))
        poses.append(sim.true_pose_world())
    worst = 0.0
    for obs, pose in zip(views, poses, strict=True):
        for enc in (ImageEncoding(75, None, "webp"), ImageEncoding()):
            sent = decode_image(enc.encode(obs.rgb))
            worst = max(worst, float(np.abs(sent.astype(np.int16) - obs.rgb).mean()))
            assert sim.true_pose_of_view(sent) == pose, (pose, enc)
    assert worst > 8.0  # the case this test is for: beyond the old pixel tolerance


def test_the_render_cache_gives_the_renders_of_the_same_pose() -> None:
    """Same pose (bit for bit): the cached arrays, read-only, equal to a fresh render; a
    depth-only render is another entry; at most ``max_views`` kept, least recent dropped."""
    sim, plain = fresh_sim(), fresh_sim()
    sim.render_cache = RenderCache(max_views=3)
    start = SE2(1.0, 1.0, 0.3)
    a = sim.reset(start)
    b = plain.reset(start)
    assert a.rgb is not None and b.rgb is not None
    assert np.array_equal(a.rgb, b.rgb) and np.array_equal(a.depth_m, b.depth_m, equal_nan=True)
    assert not a.rgb.flags.writeable and not a.depth_m.flags.writeable
    sim.step("turn_left")
    assert sim.render_cache.hits == 0
    again = sim.reset(start)
    assert again.rgb is a.rgb  # the same arrays, not a render
    assert sim.render_cache.hits == 1
    depth = sim.step("turn_left", rgb=False, depth_stride=2)  # a pose seen, but not depth-only
    assert depth.rgb is None and np.isnan(depth.depth_m[1, 1])
    assert sim.render_cache.hits == 1
    for yaw in (1.0, 1.5, 2.0):
        sim.reset(SE2(1.0, 1.0, yaw))
    misses = sim.render_cache.misses
    sim.reset(start)  # dropped: the least recently used of more than 3
    assert sim.render_cache.misses == misses + 1

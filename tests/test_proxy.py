"""The student proxy on a recorded history folder: cached structuring, small replies that
carry nothing of the history, error replies for bad requests."""

from __future__ import annotations

import io
from pathlib import Path

import cbor2
import numpy as np
import pytest
from PIL import Image

from connav.data.episodes import make_episode
from connav.data.history import load_history, write_history
from connav.eval.episode import EpisodeRunner
from connav.transfer.localizers import PlaceClasses, SyntheticLocalizer
from connav.transfer.messages import (
    ErrorReply,
    LocalizeQuery,
    LocalizeReply,
    ObjectMapQuery,
    ObjectMapReply,
    decode,
    encode,
)
from connav.transfer.proxy import StudentProxy, encode_image
from connav.world.targets import target_images


@pytest.fixture(scope="module")
def setup(house, tmp_path_factory):  # type: ignore[no-untyped-def]
    runner = EpisodeRunner(house.scene, house.config)
    target = house.scene.targets[0].id
    ep = make_episode(house.scene, runner.sim.nav, runner.sim.renderer, target, "start", 0)
    h = runner.teacher_history(ep, 224)  # the teacher's camera (TransferConfig)
    folder = tmp_path_factory.mktemp("hist") / "h"
    write_history(folder, h.poses, h.rgb, h.depth_m, h.camera)
    return runner, target, folder


def test_structuring_is_cached_next_to_the_history(setup, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    runner, _target, folder = setup
    first = StudentProxy(load_history(folder), runner.matcher)
    cached = list((folder / ".connav").glob("codes-*.npy"))
    assert len(cached) == 1

    def boom(*_a: object) -> None:
        raise AssertionError("the codes were recomputed")

    monkeypatch.setattr(runner.matcher, "view_codes", boom)
    again = StudentProxy(load_history(folder), runner.matcher)
    np.testing.assert_allclose(again.codes, first.codes, atol=1e-3)  # float16 on disk


def test_object_map_reply_is_small_and_carries_nothing_of_the_history(setup) -> None:  # type: ignore[no-untyped-def]
    runner, target, folder = setup
    history = load_history(folder)
    proxy = StudentProxy(history, runner.matcher)
    code = runner.target_code(target)
    reply_bytes = proxy.handle(encode(ObjectMapQuery(3, code=code)))
    reply = decode(reply_bytes)
    assert isinstance(reply, ObjectMapReply) and reply.request_id == 3
    assert 0 < len(reply.map.indices) <= 256
    assert len(reply_bytes) <= 1024
    raw = cbor2.loads(reply_bytes)
    assert set(raw) == {"v", "id", "kind", "map"} and set(raw["map"]) == {"grid", "n", "w", "z"}
    # No 24-byte run of any history image or of the cached codes is in the reply.
    rng = np.random.default_rng(0)
    for blob in (history.rgb.tobytes(), proxy.codes.astype(np.float16).tobytes()):
        for start in rng.integers(0, len(blob) - 24, size=200):
            assert blob[start : start + 24] not in reply_bytes
    # A (lossless) target image works as well as a code: the same map up to the float16
    # rounding of the code on the wire.
    obj = runner.scene.object(target)
    _, images = target_images([obj], runner.sim.nav, runner.sim.renderer, 0)
    buf = io.BytesIO()
    Image.fromarray(images[0]).save(buf, format="PNG")
    by_image = decode(proxy.handle(encode(ObjectMapQuery(4, image=buf.getvalue()))))
    assert isinstance(by_image, ObjectMapReply)
    same = np.intersect1d(by_image.map.indices, reply.map.indices)
    assert len(same) >= 0.8 * max(len(reply.map.indices), len(by_image.map.indices))


def test_bad_requests_get_error_replies_and_the_proxy_goes_on(setup) -> None:  # type: ignore[no-untyped-def]
    runner, target, folder = setup
    proxy = StudentProxy(load_history(folder), runner.matcher)
    bad = [
        b"garbage",
        encode(ObjectMapQuery(5, code=np.ones(7, np.float32))),  # wrong length
        encode(ObjectMapQuery(6, code=np.zeros(128, np.float32))),  # zero vector
        encode(ObjectMapQuery(7, image=b"not an image")),
        encode(LocalizeQuery(8, encode_image(np.zeros((8, 8, 3), np.uint8)))),  # no localiser
        encode(ErrorReply(9, "a reply is not a request")),
    ]
    for data in bad:
        reply = decode(proxy.handle(data))
        assert isinstance(reply, ErrorReply), reply
        assert reply.error
    ok = decode(proxy.handle(encode(ObjectMapQuery(10, code=runner.target_code(target)))))
    assert isinstance(ok, ObjectMapReply)


def _png(height_px: int, width_px: int) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(np.full((height_px, width_px, 3), 128, np.uint8)).save(buf, format="PNG")
    return buf.getvalue()


def test_tiny_or_out_of_shape_images_get_one_clear_error(setup) -> None:  # type: ignore[no-untyped-def]
    runner, target, folder = setup
    history = load_history(folder)
    truth = history.pose(0)
    loc = SyntheticLocalizer(
        PlaceClasses(history.poses), 0.0, lambda _img: truth, np.random.default_rng(0)
    )
    proxy = StudentProxy(history, runner.matcher, loc)  # its camera: 224 x 224
    refused = [
        (ObjectMapQuery(1, image=_png(1, 1)), "image of 1x1 px is smaller than 16 px a side"),
        (LocalizeQuery(2, _png(1, 1)), "image of 1x1 px is smaller than 16 px a side"),
        (LocalizeQuery(3, _png(20, 300)), "image of 300x20 px has aspect ratio 15.00"),
    ]
    for msg, words in refused:
        reply = decode(proxy.handle(encode(msg)))
        assert isinstance(reply, ErrorReply) and reply.request_id == msg.request_id
        assert words in reply.error, reply.error
    view = decode(proxy.handle(encode(LocalizeQuery(4, encode_image(history.rgb[0])))))
    assert isinstance(view, LocalizeReply)
    obj = runner.scene.object(target)
    _, images = target_images([obj], runner.sim.nav, runner.sim.renderer, 0)
    target_reply = decode(proxy.handle(encode(ObjectMapQuery(5, image=encode_image(images[0])))))
    assert isinstance(target_reply, ObjectMapReply)
    # A target photo may come from any camera: its shape is not held against this one's.
    wide = decode(proxy.handle(encode(ObjectMapQuery(6, image=_png(64, 300)))))
    assert isinstance(wide, ObjectMapReply)


def test_localize_reply(setup) -> None:  # type: ignore[no-untyped-def]
    runner, _target, folder = setup
    history = load_history(folder)
    places = PlaceClasses(history.poses)
    truth = history.pose(0)
    loc = SyntheticLocalizer(places, 0.0, lambda _img: truth, np.random.default_rng(0))
    proxy = StudentProxy(history, runner.matcher, loc)
    reply = decode(proxy.handle(encode(LocalizeQuery(1, encode_image(history.rgb[0])))))
    assert isinstance(reply, LocalizeReply) and len(reply.hypotheses) == 5
    x, y, yaw, _ = reply.hypotheses[0]
    assert places.class_of(truth) == places.class_of(type(truth)(x, y, yaw))
    assert len(proxy.handle(encode(LocalizeQuery(2, encode_image(history.rgb[0]))))) < 256


def test_the_proxy_needs_depth(setup, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    runner, _target, folder = setup
    h = load_history(folder)
    out = write_history(tmp_path / "nodepth", h.poses, h.rgb, None, h.camera)
    from connav.errors import ConnavError

    with pytest.raises(ConnavError, match="depth"):
        StudentProxy(load_history(out), runner.matcher)


def _reference_reply(history, matcher, code, proxy):  # type: ignore[no-untyped-def]
    """The proxy's reply built the slow way: every view added to an ObjectMap one by one."""
    from scipy.special import expit

    from connav.mapping.codec import sparsify
    from connav.mapping.object_map import ObjectMap

    om = ObjectMap(proxy.grid, history.camera, proxy.map_config)
    codes = matcher.view_codes(history.rgb)
    for i in range(len(history)):
        om.add_view(history.depth_m[i], history.pose(i), matcher.scores(code, codes[i]))
    lo = om.logodds()
    return lo, sparsify(np.where(om.covered(), expit(lo), 0.0), proxy.grid, proxy.top_k, 0.5)


def test_the_answer_equals_the_map_built_view_by_view(setup, house) -> None:  # type: ignore[no-untyped-def]
    """Several targets on two histories (both scenarios): the precomputed answer is the same
    map as adding each view to an object map, to float rounding, and the same reply."""
    runner, _target, _folder = setup
    compared = 0
    for scenario in ("start", "start_goal"):
        target = house.scene.targets[1].id
        ep = make_episode(house.scene, runner.sim.nav, runner.sim.renderer, target, scenario, 0)
        history = runner.teacher_history(ep, 224)
        proxy = StudentProxy(history, runner.matcher)
        for obj in house.scene.targets[:3]:
            code = runner.target_code(obj.id)
            lo_ref, ref = _reference_reply(history, runner.matcher, code, proxy)
            sims = runner.matcher.scores(code, proxy.codes)
            lo, _covered = proxy.answers.views.logodds(sims)
            np.testing.assert_allclose(lo, lo_ref, atol=1e-4)
            got = proxy.object_map(code)
            assert np.array_equal(got.indices, ref.indices)
            np.testing.assert_allclose(got.values, ref.values, atol=1e-5)
            compared += int(len(ref.indices) > 0)
    assert compared >= 3  # the comparison saw real peaks, not only empty replies


def test_view_geometry_is_cached_next_to_the_history(setup, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    from connav.mapping.object_map import ObjectMap

    runner, target, folder = setup
    first = StudentProxy(load_history(folder), runner.matcher)
    assert len(list((folder / ".connav").glob("views-*.npz"))) == 1

    def boom(*_a: object, **_k: object) -> None:
        raise AssertionError("the view geometry was recomputed")

    monkeypatch.setattr(ObjectMap, "view_geometry", boom)
    again = StudentProxy(load_history(folder), runner.matcher)
    code = runner.target_code(target)
    a, b = first.object_map(code), again.object_map(code)
    assert np.array_equal(a.indices, b.indices)
    np.testing.assert_allclose(a.values, b.values, atol=1e-3)  # codes are float16 on disk


def test_a_damaged_geometry_cache_is_made_again(setup) -> None:  # type: ignore[no-untyped-def]
    runner, target, folder = setup
    first = StudentProxy(load_history(folder), runner.matcher)
    (cache,) = (folder / ".connav").glob("views-*.npz")
    cache.write_bytes(cache.read_bytes()[:100])  # truncated
    again = StudentProxy(load_history(folder), runner.matcher)
    code = runner.target_code(target)
    assert np.array_equal(first.object_map(code).indices, again.object_map(code).indices)
    assert len(cache.read_bytes()) > 100  # written whole again


def test_a_batch_of_requests_gets_each_request_s_reply(setup) -> None:  # type: ignore[no-untyped-def]
    """``handle_many``: object-map queries by code answered together, everything else one by
    one, replies in the requests' order; each byte for byte the reply of ``handle`` (the
    batch's scores are each target's own matrix-vector products, ``CellHead.scores_columns``)."""
    runner, _target, folder = setup
    history = load_history(folder)
    proxy = StudentProxy(history, runner.matcher)
    codes = [runner.target_code(o.id) for o in runner.scene.targets[:4]]
    requests = [
        encode(ObjectMapQuery(1, code=codes[0])),
        b"\xff not cbor",
        encode(ObjectMapQuery(3, code=codes[1])),
        encode(ObjectMapQuery(4, code=np.zeros(len(codes[0]), np.float32))),  # refused
        encode(ObjectMapQuery(5, image=encode_image(history.rgb[0]))),  # by image: alone
        encode(ObjectMapQuery(6, code=codes[2])),
        encode(ObjectMapQuery(7, code=codes[3])),
    ]
    got = proxy.handle_many(requests)
    assert len(got) == len(requests)
    assert got == [proxy.handle(r) for r in requests]
    maps = [decode(r) for r in got]
    peaks = sum(isinstance(m, ObjectMapReply) and len(m.map.indices) > 0 for m in maps)
    assert peaks >= 2  # real maps were compared, not only empty ones
    assert proxy.handle_many(requests[:1]) == [proxy.handle(requests[0])]  # one: exactly


def test_scores_split_over_two_threads_are_bit_for_bit(setup) -> None:  # type: ignore[no-untyped-def]
    """A served query with a core to spare scores the cells from a block boundary on in a
    helper thread: the scores equal the unsplit ones bit for bit, for one target and several,
    over a matrix that is not a whole number of blocks, on one BLAS thread (as served)."""
    from concurrent.futures import ThreadPoolExecutor

    import threadpoolctl

    from connav.perception.cellhead import SCORE_BLOCK_CELLS
    from connav.transfer.proxy import _ScoreSplit

    runner, _target, _folder = setup
    rng = np.random.default_rng(5)
    columns = rng.standard_normal((128, 3 * SCORE_BLOCK_CELLS + 77)).astype(np.float32)
    columns /= np.linalg.norm(columns, axis=0, keepdims=True)
    targets = rng.standard_normal((3, 128)).astype(np.float32)
    with threadpoolctl.threadpool_limits(1, user_api="blas"), ThreadPoolExecutor(1) as helper:
        for t in (targets[:1], targets):
            whole = runner.matcher.scores_columns(t, columns)
            split = _ScoreSplit.split(runner.matcher, t, columns, helper)
            assert split.shape == whole.shape == (len(t), columns.shape[1])
            assert np.array_equal(split, whole)


def test_the_column_major_rows_answer_as_the_views_own_layout(setup) -> None:  # type: ignore[no-untyped-def]
    """``MapAnswers`` keeps its cells by (view, column, feature row): its scores equal the
    views' cell scores in their own ``(views, h, w)`` layout (``scores``, another product)
    to float rounding, and its maps are those of its scores read in that layout, bit for
    bit, for every target of the house (the dense path too)."""
    runner, _target, folder = setup
    from scipy.special import expit

    proxy = StudentProxy(load_history(folder), runner.matcher)
    answers, views = proxy.answers, proxy.answers.views
    grid = views.grid
    codes = proxy.codes
    assert np.shares_memory(codes, answers._columns)  # one copy of the codes, not two
    # The map's tables per stacked entry: int32 cell and column, the seen-free flag twice,
    # the run bits in one byte (7 feature rows) - 11 bytes, not the 36 of int64 / float64.
    assert views._by_cell is not None
    per_entry = sum(a.nbytes for a in (views._cells, views._seen_free, *views._by_cell[1:]))
    assert per_entry / len(views._cells) <= 11
    rows = codes.reshape(-1, codes.shape[-1])  # by (view, feature row, column)
    for obj in runner.scene.targets:
        unit = proxy._unit_code(runner.target_code(obj.id))
        own = runner.matcher.scores(unit, rows).reshape(codes.shape[:3])
        sims = answers._grid_sims(runner.matcher.scores_columns(unit[None], answers._columns)[0])
        np.testing.assert_allclose(sims, own, rtol=0, atol=1e-4)
        cells, lo = views.peaks(sims)
        expected = np.zeros(grid.rows * grid.cols, dtype=np.float32)
        expected[cells] = expit(lo)
        assert np.array_equal(answers.probabilities(unit[None])[0].ravel(), expected)
        lo_all, covered = views.logodds(sims)
        prob, cov = answers.dense_probability(unit)
        assert np.array_equal(prob, expit(lo_all).astype(np.float32))
        assert np.array_equal(cov, covered)


@pytest.fixture(scope="module")
def validation_house():  # type: ignore[no-untyped-def]
    """Validation house 2000 and an episode runner on it (the real renderer and CNN)."""
    from connav.config import WorldConfig
    from connav.world.houses import generate_house

    world = WorldConfig()
    scene = generate_house(2000, world)
    return scene, EpisodeRunner(scene, world)


def test_a_drive_that_claims_nothing_is_read_again_from_the_lower_offset(
    validation_house,  # type: ignore[no-untyped-def]
) -> None:
    """Validation house 2000, start_goal, target 3: the teacher's drive (12 views at 224 px)
    sees the target once and no cell reaches even odds at offset 6, so without the second
    reading the proxy has nothing to send; read again from 4, the served answer's best cell
    lies 0.15 m from the target (measured; within 1 m asserted)."""
    import dataclasses

    from connav.geometry import SE2
    from connav.mapping.object_map import TEACHER_MAP_CONFIG

    scene, runner = validation_house
    ep = make_episode(scene, runner.sim.nav, runner.sim.renderer, 3, "start_goal", 0)
    history = runner.teacher_history(ep, 224)
    code = runner.target_code(3)
    once = dataclasses.replace(TEACHER_MAP_CONFIG, fallback_offset=None)
    assert len(StudentProxy(history, runner.matcher, map_config=once).object_map(code).indices) == 0
    served = StudentProxy(history, runner.matcher).object_map(code)
    assert len(served.indices) > 0
    dense = served.dense()
    best = np.unravel_index(int(np.argmax(dense)), dense.shape)
    xy = SE2(*ep.teacher_path[0]).apply(served.grid.cell_to_world(np.array([best]))[0])
    assert float(np.hypot(*(xy - scene.object(3).centre[:2]))) < 1.0


def test_the_stacked_map_equals_the_map_built_view_by_view_at_the_bands_edges(
    validation_house,  # type: ignore[no-untyped-def]
) -> None:
    """Validation house 2000, start, target 6, its drive's 224 px views in the house's own
    frame and grid (as ``connav head report`` maps them): two cells lie at the edge of a
    column's band, where the stacked map once compared distances in float32 and the
    view-by-view map in float64, and the two differed there by a whole term (4.0). Now the
    same cells are in the band, and the maps are equal to float rounding of the sums."""
    from connav.geometry import SE2
    from connav.mapping.object_map import TEACHER_MAP_CONFIG, ObjectMap, StackedViews

    scene, runner = validation_house
    ep = make_episode(scene, runner.sim.nav, runner.sim.renderer, 6, "start", 0)
    camera = runner.config.with_camera_px(224).camera
    poses = [SE2(*p) for p in ep.teacher_path]
    views = [runner.sim.renderer.render(p, camera) for p in poses]
    rgb = np.stack([v.rgb for v in views])
    sims = runner.matcher.scores(runner.target_code(6), runner.matcher.view_codes(rgb))
    grid = runner.sim.nav.grid
    om = ObjectMap(grid, camera, TEACHER_MAP_CONFIG)
    geometries = [om.view_geometry(v.depth_m, p, s.shape) for v, p, s in zip(views, poses, sims)]
    for g, s in zip(geometries, sims):
        om.add_view(None, None, s, geometry=g)
    lo, covered = StackedViews(grid, TEACHER_MAP_CONFIG, geometries).logodds(sims)
    np.testing.assert_allclose(lo, om.logodds(), atol=1e-4)
    assert np.array_equal(covered, om.covered())

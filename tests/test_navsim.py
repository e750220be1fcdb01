"""The navsim source on fixtures built from the real bundled nuScenes scenes (tests/navsim_fixtures.py)."""

from __future__ import annotations

import dataclasses
import pickle
import shutil

import numpy as np
import pytest
from shapely.geometry import Point

from fte_pipeline.geometry.se2 import to_local, yaw_from_quaternion, yaw_pyquaternion
from fte_pipeline.runner.executor import run_stage
from fte_pipeline.scene.datatypes import AGENT_T0_INDEX, AGENT_TIMES
from fte_pipeline.scoring.api import scene_context, score_human
from fte_pipeline.scoring.config import ScorerConfig
from fte_pipeline.scoring.pdm_closed import pdm_closed_proposals
from fte_pipeline.sources.navsim import NavsimAdapter
from fte_pipeline.sources.navsim_log import SceneFilter, read_log
from fte_pipeline.sources.nuplan_map import load_map
from fte_pipeline.sources.nuplan_route import correct_route, navsim_route
from fte_pipeline.sources.scenarionet import ScenarioNetAdapter
from fte_pipeline.sources.stage import IngestConfig, window_config

from navsim_fixtures import LOG_NAMES, NUSCENES, SCENES, write_log

EVERY_FRAME = "num_history_frames: 4\nnum_future_frames: 10\nframe_interval: 1\nhas_route: true\nmax_scenes: null\nlog_names: null\ntokens: null\n"


@pytest.fixture
def fixture(navsim_fixture):
    return navsim_fixture


def _write_filter(path, **fields):
    text = "_target_: navsim.common.dataclasses.SceneFilter\n_convert_: 'all'\n" + EVERY_FRAME
    for key, value in fields.items():
        lines = [line for line in text.splitlines() if not line.startswith(f"{key}:")]
        if isinstance(value, list):
            lines += [f"{key}:"] + [f"  - '{v}'" for v in value]
        else:
            lines += [f"{key}: {'null' if value is None else value}"]
        text = "\n".join(lines) + "\n"
    path.write_text(text)
    return str(path)


def _adapter(fixture, scene_filter="", **extra):
    cfg = IngestConfig(navsim_maps_root=str(fixture.maps_root), navsim_scene_filter=scene_filter, **extra)
    adapter = NavsimAdapter()
    adapter.configure(cfg)
    return adapter, cfg


def _scenes(fixture, scene_filter="", root=None, **extra):
    adapter, cfg = _adapter(fixture, scene_filter, **extra)
    scenes, failures = [], []
    for log in adapter.discover(root or fixture.log_dir):
        s, f = adapter.build_scenes(log, window_config(cfg))
        scenes += s
        failures += f
    return scenes, failures


def reference_tokens(frames_by_log: dict[str, list[dict]], sf: SceneFilter) -> list[str]:
    """NAVSIM's ``filter_scenes`` as spec navsim-openscene.md §3.1 states it, written independently here."""
    out: dict[str, None] = {}
    num = sf.num_history_frames + sf.num_future_frames
    step = sf.frame_interval or num
    for name, frames in frames_by_log.items():
        if sf.log_names is not None and name not in sf.log_names:
            continue
        for start in range(0, len(frames), step):
            window = frames[start : start + num]
            if len(window) < num:
                continue
            current = window[sf.num_history_frames - 1]
            if sf.has_route and not current["roadblock_ids"]:
                continue
            if sf.tokens is not None and current["token"] not in sf.tokens:
                continue
            out.setdefault(current["token"], None)
            if sf.max_scenes is not None and len(out) >= sf.max_scenes:
                return list(out)
    return list(out)


def test_token_selection_equals_navsim_windowing(fixture, tmp_path):
    logs = {p.stem: read_log(p) for p in fixture.logs}
    # a window without a route at its current frame, and a short log that yields no window
    names = sorted(logs)
    for k in (5, 6, 7):
        logs[names[0]][k]["roadblock_ids"] = []
    del logs[names[0]][20]  # a dropped frame (time gap): NAVSIM never checks timestamps
    empty = logs[names[1]][9]  # a frame without boxes, written as OpenScene does (gt_names float64)
    empty["anns"] = {"gt_boxes": np.zeros((0, 7)), "gt_names": np.array([]), "gt_velocity_3d": np.zeros((0, 3)),
                     "instance_tokens": [], "track_tokens": []}
    root = tmp_path / "logs"
    for name, frames in logs.items():
        write_log(root / f"{name}.pkl", frames)
    write_log(root / "short.pkl", logs[names[1]][:13])
    logs["short"] = logs[names[1]][:13]
    ordered = {n: logs[n] for n in sorted(logs)}
    some = [f["token"] for f in logs[names[1]][3:30:4]] + ["ffffffffffffffff"]
    cases = [
        dict(),
        dict(frame_interval=None),
        dict(frame_interval=3),
        dict(has_route="false"),
        dict(tokens=some),
        dict(log_names=[names[1]]),
        dict(max_scenes=7),
    ]
    for k, case in enumerate(cases):
        path = _write_filter(tmp_path / f"filter{k}.yaml", **case)
        from fte_pipeline.sources.navsim_log import load_scene_filter

        sf = load_scene_filter(path)
        scenes, _ = _scenes(fixture, path, root=root)
        expected = reference_tokens(ordered, sf)
        assert [s.token for s in scenes] == expected, case
        assert len(expected) > 0
    # the scene token is the current frame's token: frame index 3 of the window
    scenes, failures = _scenes(fixture, _write_filter(tmp_path / "f.yaml"), root=root)
    assert not failures
    at_empty = next(s for s in scenes if s.token == empty["token"])
    # no box at t0: an agent valid there can only be one seen once in the future frames, held constant (NAVSIM)
    held = at_empty.agents.valid[:, AGENT_T0_INDEX]
    future = at_empty.agents.poses[held, AGENT_T0_INDEX:]
    assert at_empty.agents.valid.any() and np.allclose(future, future[:, :1])
    first = [s for s in scenes if s.log_id == logs[names[1]][0]["log_name"]][0]
    assert first.token == logs[names[1]][3]["token"] and first.timestamp_us == logs[names[1]][3]["timestamp"]
    # --max-scenes overrides and caps across logs (sorted order)
    capped, _ = _scenes(fixture, _write_filter(tmp_path / "g.yaml"), root=root, max_scenes=30)
    assert [s.token for s in capped] == reference_tokens(ordered, dataclasses.replace(load_scene_filter(tmp_path / "g.yaml"), max_scenes=30))


def test_yaw_conventions_differ_and_pyquaternion_is_used():
    q = np.array([0.9, 0.1, -0.2, 0.35]) * 1.7  # non-unit, with roll and pitch
    w, x, y, z = q / np.linalg.norm(q)
    assert yaw_pyquaternion(*q) == pytest.approx(np.arctan2(2 * (w * z - x * y), 1 - 2 * (y * y + z * z)))
    assert abs(yaw_pyquaternion(*q) - yaw_from_quaternion(w, x, y, z)) > 0.05
    pure = np.array([np.cos(0.4), 0.0, 0.0, np.sin(0.4)])  # yaw 0.8 only: both agree
    assert yaw_pyquaternion(*pure) == pytest.approx(0.8) == yaw_from_quaternion(*pure)


def test_box_at_known_global_pose_lands_at_the_expected_local_pose(fixture, tmp_path):
    scenes, failures = _scenes(fixture, _write_filter(tmp_path / "f.yaml"))
    assert not failures
    name = next(iter(SCENES))
    location, epsg, offset, _ = SCENES[name]
    rec = ScenarioNetAdapter().load(NUSCENES / "scenarionet" / name)
    frames = read_log(fixture.log_dir / f"{LOG_NAMES[name]}.pkl")
    scene = [s for s in scenes if s.log_id == LOG_NAMES[name]][4]
    frame = next(f for f in frames if f["token"] == scene.token)
    step = frames.index(frame) * 5
    q = frame["ego2global_rotation"]
    # the ego pose uses pyquaternion's yaw of the stored (rolled, non-unit) quaternion, not the ZYX formula
    assert scene.ego.global_pose[2] == pytest.approx(yaw_pyquaternion(*q), abs=1e-12)
    assert abs(yaw_from_quaternion(*(q / np.linalg.norm(q))) - yaw_pyquaternion(*q)) > 1e-5
    checked = 0
    for k, tid in enumerate(scene.agents.ids):
        src = [i for i, t in enumerate(rec.track_ids) if __import__("hashlib").sha256(f"track/{t}".encode()).hexdigest()[:16] == tid]
        if not src or not rec.track_valid[src[0], step]:
            continue
        glob = rec.track_poses[src[0], step].copy()
        glob[:2] += offset
        expected = to_local(glob, scene.ego.global_pose)
        got = scene.agents.poses[k, AGENT_T0_INDEX]
        assert np.allclose(got[:2], expected[:2], atol=1e-6) and abs(np.angle(np.exp(1j * (got[2] - expected[2])))) < 1e-9
        # with the ZYX yaw the same box would land elsewhere: the conventions are distinguishable
        zyx = np.r_[scene.ego.global_pose[:2], yaw_from_quaternion(*(q / np.linalg.norm(q)))]
        if np.hypot(*expected[:2]) > 10:
            assert np.hypot(*(to_local(glob, zyx)[:2] - expected[:2])) > 1e-4
        checked += 1
    assert checked >= 10
    # agents live on the 0.1 s grid; a box seen at 2 Hz is interpolated between sightings
    assert np.isclose(AGENT_TIMES[AGENT_T0_INDEX], 0.0) and scene.agents.valid[:, AGENT_T0_INDEX + 1 : AGENT_T0_INDEX + 5].any()


def test_ego_state_comes_from_ego_dynamic_state_and_the_command_from_the_log(fixture, tmp_path):
    scenes, _ = _scenes(fixture, _write_filter(tmp_path / "f.yaml"))
    frames = {f["token"]: (i, f, p) for p in fixture.logs for i, f in enumerate(read_log(p))}
    for scene in scenes[:10]:
        i, frame, path = frames[scene.token]
        log = read_log(path)
        assert np.allclose(scene.ego.velocity, frame["ego_dynamic_state"][:2]) and np.allclose(scene.ego.acceleration, frame["ego_dynamic_state"][2:])
        assert scene.ego.command_source == "log" and np.array_equal(scene.ego.command, frame["driving_command"])
        nxt = log[i + 8]
        glob = np.r_[nxt["ego2global_translation"][:2], yaw_pyquaternion(*nxt["ego2global_rotation"])]
        assert np.allclose(scene.ego.future_poses[-1], to_local(glob, scene.ego.global_pose), atol=1e-9)
        assert np.allclose(scene.ego.history_poses[-1], 0.0) and scene.ego.size[0] == pytest.approx(5.176)


def test_camera_comes_from_sensor_blobs_and_a_missing_one_is_none(fixture, tmp_path):
    scenes, failures = _scenes(fixture, _write_filter(tmp_path / "f.yaml"))
    with_cam = [s for s in scenes if s.camera is not None]
    assert with_cam and {s.log_id for s in with_cam} == {LOG_NAMES["sd_nuscenes_v1.0-mini_scene-0061.pkl"]}
    assert all(s.camera.name == "CAM_F0" and (s.camera.width, s.camera.height) == (1600, 900) for s in with_cam)
    assert any(s.camera is None for s in scenes) and not failures


def test_traffic_lights_reach_tlc(fixture, tmp_path):
    sf = _write_filter(tmp_path / "f.yaml")
    scenes, _ = _scenes(fixture, sf)
    raw = ScorerConfig(human_penalty_filter=False)  # the filter would excuse the human from its own failures
    assert all(score_human(s, raw)["tlc"].iloc[0] == 1.0 for s in scenes)  # fixture: red only off the route
    root = tmp_path / "logs"
    for log in fixture.logs:  # every listed connector red
        frames = read_log(log)
        for f in frames:
            f["traffic_lights"] = [(lane, True) for lane, _ in f["traffic_lights"]]
        write_log(root / log.name, frames)
    red, _ = _scenes(fixture, sf, root=root)
    # the scorer caches per (token, config) and the edited logs keep their tokens: score them under another config
    raw_red = dataclasses.replace(raw, pdm_cache_size=raw.pdm_cache_size + 1)
    tlc = np.array([score_human(s, raw_red)["tlc"].iloc[0] for s in red])
    on_route = [set(map(str, s.traffic_lights.lane_ids[s.traffic_lights.is_red[:, 0]])) & set(map(str, s.route.lane_ids)) for s in red]
    assert (tlc == 0).sum() >= 3 and all(on_route[k] for k in np.flatnonzero(tlc == 0))


def test_speed_limit_reaches_pdm_closed(fixture, tmp_path):
    scenes, _ = _scenes(fixture, _write_filter(tmp_path / "f.yaml"))
    config = ScorerConfig()
    limits = {round(v, 2) for *_, v in SCENES.values()}
    seen = 0
    for scene in scenes:
        ctx = scene_context(scene, config)
        if not np.isfinite(ctx.speed_limit):
            continue
        assert round(ctx.speed_limit, 2) in limits
        seen += 1
        fallback = dataclasses.replace(ctx, speed_limit=float("nan"))
        a, b = pdm_closed_proposals(ctx, config), pdm_closed_proposals(fallback, config)
        if not np.allclose(a, b):
            speed = np.hypot(*np.diff(a[4::5, :, :2], axis=1).transpose(2, 0, 1)) / 0.1  # full-speed proposals
            assert speed.max() <= ctx.speed_limit + 0.2
            return
    pytest.fail(f"no scene where the speed limit changed PDM-Closed ({seen} scenes had a limit)")


def test_route_correction_prepends_and_fills_gaps(fixture):
    frames = read_log(fixture.logs[0])
    nmap = load_map(fixture.maps_root, frames[0]["map_location"])
    lookup = nmap.block_lookup()
    frame = frames[20]
    pose = np.r_[frame["ego2global_translation"][:2], yaw_pyquaternion(*frame["ego2global_rotation"])]
    full = list(frame["roadblock_ids"])
    here = navsim_route(nmap, full, pose, Point(pose[:2]).buffer(1.0))
    own = str(nmap.roadblock_ids[nmap.lane_lookup()[here.start_lane]])  # the block the ego is in
    k = full.index(own)
    assert here.block_ids == full and len(here.centerline) > 10  # the logged route needs no correction

    def corrected(ids):
        return [str(nmap.block_ids[b]) for b in correct_route(nmap, [lookup[r] for r in ids], pose)]

    # Fix 1: a route starting two blocks ahead of the ego gets the ego's blocks prepended (backward BFS)
    assert corrected(full[k + 2 :]) == full[k:]
    # Fix 2: a roadblock connector missing in the middle is found again by the forward BFS
    gap = next(j for j in range(k + 1, len(full) - 1) if nmap.block_is_connector[lookup[full[j]]])
    assert corrected(full[:gap] + full[gap + 1 :]) == full
    # the route lanes are every lane of the corrected blocks, the start lane one of them
    assert set(here.lane_ids) == {str(nmap.lane_ids[i]) for b in full for i in nmap.block_lanes[lookup[b]]}


def test_bad_inputs_are_failures_and_the_other_logs_are_ingested(fixture, tmp_path):
    root = tmp_path / "openscene" / "navsim_logs" / "mini"
    maps = tmp_path / "maps"
    shutil.copytree(fixture.log_dir, root)
    shutil.copytree(fixture.maps_root, maps)
    good = read_log(fixture.logs[0])
    (root / "truncated.pkl").write_bytes(pickle.dumps(good, protocol=5)[:5000])

    class Evil:
        def __reduce__(self):
            return (print, ("pwned",))

    (root / "forbidden.pkl").write_bytes(pickle.dumps([Evil()]))
    write_log(root / "short.pkl", good[:13])
    # the Boston map loses a layer: its log fails, naming the file and the layer
    from navsim_fixtures import write_gpkg, build_map, VERSIONS
    name = "sd_nuscenes_v1.0-mini_scene-1077.pkl"
    location, epsg, offset, speed = SCENES[name]
    fmap = build_map(ScenarioNetAdapter().load(NUSCENES / "scenarionet" / name), epsg, np.asarray(offset), speed)
    write_gpkg(maps / location / VERSIONS[location] / "map.gpkg", fmap.rows, omit=("baseline_paths",))
    run = tmp_path / "run"
    manifest = run_stage("ingest", run, {"sources": [f"navsim:{root}"], "navsim_maps_root": str(maps),
                                         "navsim_scene_filter": _write_filter(tmp_path / "f.yaml")}, show_progress=False)
    failures = manifest["failures"]
    by_file = {f["source"].split("/")[-1]: f for f in failures}
    assert "truncated" in by_file["truncated.pkl"]["error"]
    assert "builtins.print" in by_file["forbidden.pkl"]["error"]
    gpkg_fail = [f for f in failures if f["source"].endswith("map.gpkg")]
    assert gpkg_fail and gpkg_fail[0]["field"] == "baseline_paths" and "missing" in gpkg_fail[0]["error"]
    assert manifest["summary"]["scenes_per_source"]["navsim"] == 25  # the Singapore log still fully ingested


def test_agrees_with_the_navsim_devkit_when_installed(fixture, tmp_path, monkeypatch):
    """Optional cross-check against navsim's own SceneLoader (skipped unless the devkit is importable)."""
    dataloader = pytest.importorskip("navsim.common.dataloader")
    dataclasses_ = pytest.importorskip("navsim.common.dataclasses")
    monkeypatch.setenv("NUPLAN_MAPS_ROOT", str(fixture.maps_root))
    sf = dataclasses_.SceneFilter(num_history_frames=4, num_future_frames=10, frame_interval=1, has_route=True)
    loader = dataloader.SceneLoader(fixture.log_dir, fixture.sensor_root, sf)
    ours, _ = _scenes(fixture, _write_filter(tmp_path / "f.yaml"))
    assert sorted(loader.tokens) == sorted(s.token for s in ours)
    for scene in ours[::7]:
        theirs = loader.get_scene_from_token(scene.token)
        frame = theirs.frames[3]
        assert np.allclose(frame.ego_status.ego_pose, scene.ego.global_pose, atol=1e-9)
        assert np.allclose(frame.ego_status.ego_velocity, scene.ego.velocity, atol=1e-6)
        future = theirs.get_future_trajectory(8).poses
        assert np.allclose(future, scene.ego.future_poses, atol=1e-5)
        boxes = {t: b for t, b in zip(frame.annotations.track_tokens, frame.annotations.boxes)}
        for k, tid in enumerate(scene.agents.ids):
            if tid in boxes and scene.agents.valid[k, AGENT_T0_INDEX]:
                b = boxes[tid]
                local = scene.agents.poses[k, AGENT_T0_INDEX]
                assert np.allclose(local[:2], b[:2], atol=1e-6)


def test_segment_interpolation_matches_per_track_interp1d():
    """The vectorised interpolation equals NAVSIM's per-track ``interp1d`` over each track's own sightings."""
    from scipy.interpolate import interp1d

    from fte_pipeline.sources.navsim import interpolate_segment

    rng = np.random.default_rng(3)
    n, f = 40, 11
    times = np.arange(f) * 0.5
    grid = np.round(np.arange(51) * 0.1, 6)
    state = rng.normal(size=(n, f, 5)) * [20, 20, 3, 5, 5]
    state[..., 2] = np.angle(np.exp(1j * np.cumsum(rng.normal(0, 1.5, (n, f)), axis=1)))  # headings crossing +-pi
    seen = rng.random((n, f)) < 0.6
    seen[0] = False
    seen[1] = np.arange(f) == 4  # a single sighting
    out, valid = interpolate_segment(state, seen, times, grid)
    assert not valid[0].any() and valid[1].all() and np.allclose(out[1], state[1, 4])
    for i in range(2, n):
        t = times[seen[i]]
        if len(t) < 2:
            continue
        s = state[i, seen[i]].copy()
        s[:, 2] = np.unwrap(s[:, 2])
        inside = (grid >= t[0]) & (grid <= t[-1])
        assert np.array_equal(valid[i], inside)
        ref = interp1d(t, s, axis=0)(grid[inside])
        ref[:, 2] = np.arctan2(np.sin(ref[:, 2]), np.cos(ref[:, 2]))
        assert np.allclose(out[i, inside, :2], ref[:, :2]) and np.allclose(out[i, inside, 3:], ref[:, 3:])
        assert np.allclose(np.exp(1j * out[i, inside, 2]), np.exp(1j * ref[:, 2]))

"""select: safety thresholds, greedy diversity (no two kept trajectories within the margin), drop reasons."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from export_fixtures import score_table, straight, write_upstream
from fte_pipeline.runner.executor import run_stage
from fte_pipeline.scene.codec import arrow_to_poses
from fte_pipeline.selection.diversity import greedy_diverse, pairwise_distance
from fte_pipeline.selection.safety import safety_reasons
from fte_pipeline.selection.stage import SelectConfig, select_rows

TOK = "a" * 16


def _rows(token, human_pdms, candidates):
    rows = [{"token": token, "candidate_id": f"{token}:human", "kind": "human", "poses": straight(5.0), "pdms": human_pdms}]
    for name, poses, pdms in candidates:
        # "unknown" agrees with every geometry: these tests are about safety and diversity, not intent
        rows.append({"token": token, "candidate_id": f"{token}:{name}", "kind": "intra", "intent": "unknown", "poses": poses, "pdms": pdms})
    return rows


def _reasons(table):
    return dict(zip(table.column("candidate_id").to_pylist(), table.column("drop_reason").to_pylist()))


def test_safety_thresholds():
    scores = np.array([0.95, 0.951, 0.96, 0.99])
    human = np.array([0.9, 0.9, 0.97, np.nan])
    assert safety_reasons(scores, human).tolist() == ["unsafe_pdms", "", "below_human", ""]
    assert safety_reasons(scores, human, human_tolerance=0.02).tolist() == ["unsafe_pdms", "", "", ""]
    assert safety_reasons(scores, human, human_tolerance=None).tolist() == ["unsafe_pdms", "", "", ""]
    assert safety_reasons(scores, human, min_score=0.97).tolist() == ["unsafe_pdms"] * 3 + [""]


@pytest.mark.parametrize("metric", ["ade", "fde", "max"])
def test_greedy_keeps_no_two_within_margin(metric):
    rng = np.random.default_rng(1)
    base = straight(6.0)
    poses = base + rng.normal(scale=1.5, size=(60, 8, 3)) * np.linspace(0.2, 1.0, 8)[:, None]
    ids = [f"c{i:02d}" for i in range(60)]
    margin = float(np.quantile(pairwise_distance(poses, poses, metric), 0.2))
    reasons = greedy_diverse(poses, ids, base, margin, metric)
    kept = np.flatnonzero(reasons == "")
    assert 1 < len(kept) < 60
    d = pairwise_distance(poses[kept], poses[kept], metric)
    assert np.all(d[~np.eye(len(kept), dtype=bool)] > margin)
    assert np.all(pairwise_distance(poses[kept], base[None], metric) > margin)
    index = {c: i for i, c in enumerate(ids)}
    for i, r in enumerate(reasons):
        if r.startswith("near_selected:"):
            j = index[r.split(":", 1)[1]]
            assert reasons[j] == "" and j < i and pairwise_distance(poses[i : i + 1], poses[j : j + 1], metric)[0, 0] <= margin
        elif r == "near_human":
            assert pairwise_distance(poses[i : i + 1], base[None], metric)[0, 0] <= margin
    capped = greedy_diverse(poses, ids, base, margin, metric, max_selected=2)
    assert (capped == "").sum() == 2 and "cap" in capped.tolist()


def test_distance_metrics():
    a = straight(5.0)[None]
    b = a.copy()
    b[0, :, 1] += np.arange(8)  # lateral offsets 0..7 m
    assert pairwise_distance(a, b, "ade")[0, 0] == pytest.approx(3.5)
    assert pairwise_distance(a, b, "fde")[0, 0] == pytest.approx(7.0)
    assert pairwise_distance(a, b, "max")[0, 0] == pytest.approx(7.0)
    with pytest.raises(ValueError, match="unknown distance"):
        pairwise_distance(a, b, "hausdorff")


def test_drop_reasons_and_order():
    bad = straight(5.0)
    bad[3, 0] = np.nan
    rows = _rows(
        TOK,
        0.96,
        [
            ("unsafe", straight(9.0), 0.90),
            ("below", straight(9.0, 3.0), 0.955),
            ("nearhuman", straight(5.0, 0.5), 0.99),
            ("best", straight(8.0), 0.99),  # ties with "zbest" on pdms, wins on candidate_id
            ("zbest", straight(2.0), 0.99),
            ("dup", straight(8.0, 0.4), 0.98),
            ("far", straight(8.0, 6.0), 0.97),
            ("nanpdms", straight(3.0, -5.0), float("nan")),
            ("nanpose", bad, 0.99),
        ],
    )
    rows.append({"token": "b" * 16, "candidate_id": "orphan", "kind": "inter", "poses": straight(4.0), "pdms": 0.99})
    table, failures = select_rows(score_table(rows), SelectConfig(margin=1.0))
    r = _reasons(table)
    assert r == {
        f"{TOK}:human": "",
        f"{TOK}:unsafe": "unsafe_pdms",
        f"{TOK}:below": "below_human",
        f"{TOK}:nearhuman": "near_human",
        f"{TOK}:best": "",
        f"{TOK}:zbest": "",
        f"{TOK}:dup": f"near_selected:{TOK}:best",
        f"{TOK}:far": "",
        f"{TOK}:nanpdms": "invalid",
        f"{TOK}:nanpose": "invalid",
        "orphan": "invalid",
    }
    assert table.column("selected").to_pylist() == [v == "" for v in r.values()]
    assert {(f.scene, f.field) for f in failures} == {(TOK, "pdms"), (TOK, "poses"), ("b" * 16, "kind")}
    capped, _ = select_rows(score_table(rows), SelectConfig(margin=1.0, max_per_scene=1))
    assert _reasons(capped)[f"{TOK}:zbest"] == "cap" and _reasons(capped)[f"{TOK}:far"] == "cap"
    lax, _ = select_rows(score_table(rows), SelectConfig(margin=1.0, require_not_below_human=False))
    assert _reasons(lax)[f"{TOK}:below"] == ""


def test_order_independent_of_row_order():
    rng = np.random.default_rng(3)
    cands = [(f"c{i}", straight(5.0 + rng.normal(), rng.normal()), round(0.96 + 0.01 * rng.integers(0, 3), 2)) for i in range(20)]
    rows = _rows(TOK, 0.9, cands)
    a, _ = select_rows(score_table(rows), SelectConfig(margin=0.8))
    b, _ = select_rows(score_table(rows[::-1]), SelectConfig(margin=0.8))
    assert _reasons(a) == _reasons(b)


def test_stage_writes_every_row_and_resumes(tmp_path):
    run = tmp_path / "run"
    rows0 = _rows(TOK, 0.9, [("x", straight(7.0), 0.99), ("y", straight(7.0, 0.3), 0.98)])
    rows1 = _rows("c" * 16, 0.9, [("z", straight(3.0), 0.5)])
    write_upstream(run, "score", {"scores-00000-of-00002.parquet": score_table(rows0), "scores-00001-of-00002.parquet": score_table(rows1)})
    m = run_stage("select", run, show_progress=False)
    assert m["status"] == "complete" and m["num_rows"] == 5
    out = pq.read_table(run / "select" / "selected-00000-of-00002.parquet")
    assert out.column("drop_reason").to_pylist() == ["", "", f"near_selected:{TOK}:x"]
    assert np.array_equal(arrow_to_poses(out.column("poses")), np.stack([r["poses"] for r in rows0]))
    assert m["shards"]["selected-00000-of-00002.parquet"]["stats"]["drop_reasons"] == {"kept": 2, "near_selected": 1}
    again = run_stage("select", run, show_progress=False)
    assert all(s.get("skipped") for s in again["shards"].values()) and again["num_rows"] == 5


def test_scorer_flagged_rows_are_invalid():
    rows = _rows(TOK, 0.9, [("ok", straight(8.0), 0.99), ("flagged", straight(2.0), 0.99)])
    table = score_table(rows).append_column("valid", pa.array([True, True, False]))
    out, _ = select_rows(table, SelectConfig())
    assert _reasons(out) == {f"{TOK}:human": "", f"{TOK}:ok": "", f"{TOK}:flagged": "invalid"}
    human_bad = score_table(rows).append_column("valid", pa.array([False, True, True]))
    out, failures = select_rows(human_bad, SelectConfig())
    assert set(_reasons(out).values()) == {"invalid"} and {f.field for f in failures} == {"poses", "kind"}


def test_intent_geometry_inter_and_intra():
    """Inter rows must show their intent; intra rows their command or else the human GT's own maneuver."""

    def row(name, kind, intent, poses, token=TOK):
        return {"token": token, "candidate_id": f"{token}:{name}", "kind": kind, "intent": intent, "poses": poses, "pdms": 0.99}

    tok2 = "c" * 16
    left_lane_change = straight(8.0, 3.5)  # ends 3.5 m left, heading 0: reads "left"
    rows = [
        {"token": TOK, "candidate_id": f"{TOK}:human", "kind": "human", "intent": "straight", "poses": straight(5.0), "pdms": 0.9},
        row("intra_drift_left", "intra", "straight", left_lane_change),  # command straight, human straight: wrong
        row("intra_straight", "intra", "straight", straight(8.0, 0.5)),
        row("inter_left_ok", "inter", "left", straight(8.0, -3.0, heading=0.6)),  # heading 0.6 rad left wins
        row("inter_left_straight", "inter", "left", straight(2.0, 0.2)),  # labelled left, drives straight: wrong
        row("inter_unknown", "inter", "unknown", straight(2.0, -6.0)),
        # scene 2: command "left" but the human drives straight (a logged command the human did not follow)
        {"token": tok2, "candidate_id": f"{tok2}:human", "kind": "human", "intent": "left", "poses": straight(5.0), "pdms": 0.9},
        row("intra_like_human", "intra", "left", straight(8.0), tok2),  # shows the human's maneuver: kept
        row("intra_like_command", "intra", "left", straight(2.0, 3.0), tok2),  # shows the command: kept
        row("intra_right", "intra", "left", straight(8.0, -3.0), tok2),  # neither: wrong
    ]
    # the fixtures' end headings jump within a step (not a comfort test: the comfort bar is off)
    r = _reasons(select_rows(score_table(rows), SelectConfig(margin=0.5, max_lateral_acc=0.0))[0])
    wrong = {k.split(":", 1)[1] for k, v in r.items() if v == "intent_geometry"}
    assert wrong == {"intra_drift_left", "inter_left_straight", "intra_right"}
    assert r[f"{TOK}:inter_left_ok"] == r[f"{tok2}:intra_like_human"] == r[f"{tok2}:intra_like_command"] == ""
    off = _reasons(select_rows(score_table(rows), SelectConfig(margin=0.5, intent_geometry=False, max_lateral_acc=0.0))[0])
    assert "intent_geometry" not in off.values()


def _swerve(speed: float, lateral: float) -> np.ndarray:
    """(8, 3) constant speed with a sideways swerve out to ``lateral`` m and back, headings from the motion."""
    t = np.concatenate([[0.0], straight(speed)[:, 0] / speed])
    y = lateral * np.sin(np.pi * t / t[-1])
    x = speed * t
    heading = np.arctan2(np.gradient(y), np.gradient(x))
    return np.stack([x[1:], y[1:], heading[1:]], axis=-1)


def test_tie_break_prefers_the_smoother_candidate():
    from fte_pipeline.geometry.kinematics import rms_lateral_acceleration

    # "a" swerves (its candidate_id sorts first), "b" drives straight: equal pdms, within the margin of each other
    a, b = _swerve(8.0, 0.6), straight(8.0)
    assert rms_lateral_acceleration(a[None])[0] > 0.1 > rms_lateral_acceleration(b[None])[0]
    worse = straight(8.0, 3.0)  # a lower score keeps its place after both, whatever its comfort
    rows = _rows(TOK, 0.9, [("a", a, 0.99), ("b", b, 0.99), ("c", worse, 0.98)])
    by_id, _ = select_rows(score_table(rows), SelectConfig(margin=1.0, tie_break="candidate_id"))
    smooth, _ = select_rows(score_table(rows), SelectConfig(margin=1.0))  # the default, lateral_acc
    assert _reasons(by_id)[f"{TOK}:a"] == "" and _reasons(by_id)[f"{TOK}:b"] == f"near_selected:{TOK}:a"
    assert _reasons(smooth)[f"{TOK}:b"] == "" and _reasons(smooth)[f"{TOK}:a"] == f"near_selected:{TOK}:b"
    assert _reasons(smooth)[f"{TOK}:c"] == _reasons(by_id)[f"{TOK}:c"] == ""
    # deterministic and independent of row order
    again, _ = select_rows(score_table(rows[:1] + rows[1:][::-1]), SelectConfig(margin=1.0, tie_break="lateral_acc"))
    assert _reasons(again) == _reasons(smooth)
    with pytest.raises(ValueError, match="tie_break"):
        SelectConfig(tie_break="comfort")


def _arc(speed: float, radius: float) -> np.ndarray:
    """(8, 3) a left turn on a circle of ``radius`` m at constant ``speed`` m/s (lateral acceleration v^2 / r)."""
    t = np.arange(1, 9) * 0.5
    phi = speed * t / radius
    return np.stack([radius * np.sin(phi), radius * (1.0 - np.cos(phi)), phi], axis=-1)


def test_comfort_bar_drops_sharp_turns_at_speed():
    from fte_pipeline.geometry.kinematics import peak_lateral_acceleration

    sharp, gentle = _arc(9.0, 10.0), _arc(9.0, 40.0)  # v^2 / r: 8.1 and 2.0 m/s^2
    peaks = peak_lateral_acceleration(np.stack([sharp, gentle]))
    assert peaks[0] > 4.89 > peaks[1]
    rows = _rows(TOK, 0.9, [("sharp", sharp, 1.0), ("gentle", gentle, 1.0), ("slow", straight(2.0), 0.5)])
    default, _ = select_rows(score_table(rows), SelectConfig())
    assert _reasons(default)[f"{TOK}:sharp"] == "uncomfortable" and _reasons(default)[f"{TOK}:gentle"] == ""
    assert _reasons(default)[f"{TOK}:slow"] == "unsafe_pdms"  # the safety reasons come first
    tight, _ = select_rows(score_table(rows), SelectConfig(max_lateral_acc=1.5))
    assert _reasons(tight)[f"{TOK}:gentle"] == "uncomfortable"
    off, _ = select_rows(score_table(rows), SelectConfig(max_lateral_acc=0.0))
    assert _reasons(off)[f"{TOK}:sharp"] == "" and _reasons(off)[f"{TOK}:gentle"] == ""
    with pytest.raises(ValueError, match="max_lateral_acc"):
        SelectConfig(max_lateral_acc=-1.0)

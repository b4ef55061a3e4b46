"""reprocess on recordings without the full protocol: standing + walking, the thesis's standing + abduction."""
import csv

import numpy as np
import pytest

from calibration import session_file
from marcha_common import contract
from validation.pipeline import run_pipeline
from validation.pipeline_config import PipelineConfig
from validation.simbag import BASE_STAMP_NS, simulated_raw_streams, write_raw_bag

SEGMENTS = contract.SEGMENTS


@pytest.fixture(scope="module")
def walking_bag(simulated_raw_bag):
    return simulated_raw_bag("sw", seed=5, segments=SEGMENTS, walk_s=9.0, protocol="standing_walking")


@pytest.fixture(scope="module")
def thesis_bag(simulated_raw_bag):
    return simulated_raw_bag("thesis", seed=6, segments=SEGMENTS, walk_s=9.0, protocol="thesis")


def _angles(path):
    with open(path) as fh:
        rows = list(csv.DictReader(fh))
    stamps = np.array([float(r["stamp"]) for r in rows])
    return stamps, {k: np.array([float(r[k]) for r in rows]) for k in rows[0] if k != "stamp"}


def test_standing_walking_gives_angles_for_every_stride(run_reprocess, walking_bag, tmp_path):
    session, raw = walking_bag
    out = run_reprocess(raw, tmp_path / "out", "--csv", tmp_path / "a.csv", "--session-file", tmp_path / "s.yaml")
    assert out.returncode == 0, out.stderr
    for seg in SEGMENTS:
        assert f"calibration: {seg} method standing_walking, heading uncertainty" in out.stdout
    cal, stamp = session_file.load(tmp_path / "s.yaml")
    assert set(cal.method.values()) == {"standing_walking"} and set(cal.method) == set(SEGMENTS)
    assert all(0.0 < u < 10.0 for u in cal.uncertainty_deg.values())
    assert stamp is not None
    stamps, angles = _angles(tmp_path / "a.csv")
    t = stamps - BASE_STAMP_NS * 1e-9
    # From the start of the recording, not from where the live node would have calibrated.
    assert t[0] < session.phase("static").end_s
    for side in ("r", "l"):
        contacts = session.events[f"initial_contact_{side}"]
        assert len(contacts) >= 5
        for tc in contacts:
            k = int(np.argmin(np.abs(t - tc)))
            assert abs(t[k] - tc) < 0.02
            assert all(np.isfinite(angles[f"{j}_{side}"][k]) for j in ("hip_flexion", "knee_flexion",
                                                                        "ankle_dorsiflexion"))
        walk = (t >= session.phase("walk").start_s) & (t <= session.t[-1])
        idx = np.searchsorted(session.t, t[walk] - 1e-6)
        idx = np.minimum(idx, session.t.size - 1)
        for j in ("hip_flexion", "knee_flexion", "ankle_dorsiflexion"):
            est, truth = angles[f"{j}_{side}"][walk], session.joint_angles[f"{j}_{side}"][idx]
            assert np.corrcoef(est, truth)[0, 1] > 0.97, (j, side)
            assert np.sqrt(np.mean((est - truth) ** 2)) < np.radians(4.0), (j, side)


def test_live_timing_starts_where_the_live_node_would(walking_bag, tmp_path):
    session, raw = walking_bag
    whole = run_pipeline(raw, None, PipelineConfig())
    live = run_pipeline(raw, None, PipelineConfig(live_timing=True))
    walk_start = BASE_STAMP_NS + int(session.phase("walk").start_s * 1e9)
    assert whole.joint_angles.stamps_ns[0] < walk_start
    # the live node needs standing and a few strides first
    assert live.joint_angles.stamps_ns[0] > walk_start + int(2.0e9)
    assert len(live.joint_angles.stamps_ns) < len(whole.joint_angles.stamps_ns)
    assert set(live.calibration.method.values()) == {"standing_walking"}


def test_thesis_protocol_found_automatically_and_from_windows(run_reprocess, thesis_bag, tmp_path):
    session, raw = thesis_bag
    auto = run_pipeline(raw, None, PipelineConfig())
    assert {auto.calibration.method[s] for s in SEGMENTS if s != "pelvis"} == {"thesis"}
    st, ar, al = session.phase("static"), session.phase("abduction_r"), session.phase("abduction_l")
    out = run_reprocess(raw, tmp_path / "out", "--static", f"{st.start_s}:{st.end_s - 0.1}",
                        "--functional", f"abduction_r={ar.start_s}:{ar.end_s}",
                        "--functional", f"abduction_l={al.start_s}:{al.end_s}")
    assert out.returncode == 0, out.stderr
    assert "calibration: thigh_r method thesis" in out.stdout
    assert "calibration: pelvis method standing_walking" in out.stdout


def test_walking_too_short_is_refused_in_one_line(run_reprocess, walking_bag, tmp_path):
    session, _ = walking_bag
    s2, streams = simulated_raw_streams(seed=5, segments=SEGMENTS, walk_s=9.0, protocol="standing_walking")
    keep = s2.t < s2.phase("walk").start_s + 2.5
    path = tmp_path / "short"
    write_raw_bag(path, s2.t[keep], {s: (a[keep], g[keep]) for s, (a, g) in streams.items()})
    out = run_reprocess(path, tmp_path / "out")
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "walk a few more strides" in lines[0] and "no calibration" in lines[0], out.stderr
    assert not (tmp_path / "out").exists()

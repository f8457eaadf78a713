"""Coverage-oriented view sampling."""
from __future__ import annotations

from itertools import combinations
from pathlib import Path

import numpy as np
import pytest

from mg_factor.datasets.sampling import SamplingConfig, min_pairwise_distance, pose_distances, sample_coverage_views
from mg_factor.errors import InputError
from mg_factor.geometry import look_at

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "tabletop_box"


def ring_poses(n=40, radius=0.5, height=0.4):
    """Cameras on a circle above the origin, looking at it."""
    out = []
    for a in np.linspace(0, 2 * np.pi, n, endpoint=False):
        c = np.array([radius * np.cos(a), radius * np.sin(a), height])
        out.append(look_at(c, (0.0, 0.0, 0.0)))
    return out


def test_exact_farthest_point_spreads_evenly_on_a_ring():
    poses = ring_poses(40)
    idx = sample_coverage_views(poses, SamplingConfig(n_views=4, jitter=0.0, seed=3))
    gaps = np.diff(sorted(idx + [idx[0] + 40]))
    assert sorted(gaps.tolist()) == [10, 10, 10, 10]  # the 4 views are 90 degrees apart


def test_seeded_and_better_spread_than_random():
    poses = ring_poses(40)
    cfg = SamplingConfig(n_views=5, seed=7)
    a = sample_coverage_views(poses, cfg)
    assert a == sample_coverage_views(poses, cfg) and len(set(a)) == 5
    picks = {tuple(sample_coverage_views(poses, SamplingConfig(n_views=5, seed=s))) for s in range(20)}
    assert len(picks) > 3  # mild randomness: the seed changes the selection
    rng = np.random.default_rng(0)
    rand = [min_pairwise_distance(poses, rng.choice(40, 5, replace=False)) for _ in range(200)]
    cov = [min_pairwise_distance(poses, list(p)) for p in picks]
    assert np.median(cov) > np.percentile(rand, 95) and min(cov) > np.percentile(rand, 80)


def test_distance_is_angle_plus_scaled_centre_distance():
    poses = ring_poses(4)
    D = pose_distances(poses, centre_weight=0.0)
    z = [p[:3, 2] for p in poses]
    assert np.isclose(D[0, 2], np.arccos(z[0] @ z[2]))
    assert np.allclose(D, D.T) and np.allclose(np.diag(D), 0)


def test_bad_requests():
    with pytest.raises(InputError, match="only 3 are available"):
        sample_coverage_views(ring_poses(3), SamplingConfig(n_views=5))
    with pytest.raises(InputError, match="n_views must be >= 1"):
        sample_coverage_views(ring_poses(3), SamplingConfig(n_views=0))


@pytest.mark.realdata
@pytest.mark.skipif(not DATA.is_dir(), reason=f"tabletop_box capture not found at {DATA}")
def test_tabletop_box_sampling_covers_the_sweep():
    from mg_factor.datasets.rgbd_sequence import RGBDSequenceLoader

    L = RGBDSequenceLoader(DATA)
    poses = L.poses()
    idx = sample_coverage_views(poses, SamplingConfig(n_views=5, seed=0))
    ids = [L.view_ids()[k] for k in idx]
    # The 50 frames sweep ~65 degrees; 5 covering views reach both ends of the sweep.
    z = np.array([poses[k][:3, 2] for k in idx])
    spread = max(np.degrees(np.arccos(np.clip(z[a] @ z[b], -1, 1))) for a, b in combinations(range(5), 2))
    assert spread > 45, ids

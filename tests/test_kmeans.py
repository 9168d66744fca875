import pytest
import torch

from vqff_ns.quantize.kmeans import KMeansConfig, SphericalKMeans, assign, num_clusters, spherical_kmeans
from vqff_ns.quantize.local import normalize


def clustered(groups=3, k=10, n=600, d=32, noise=0.05, seed=0):
    g = torch.Generator().manual_seed(seed)
    centres = normalize(torch.randn(groups, k, d, generator=g))
    truth = torch.randint(k, (groups, n), generator=g)
    x = torch.gather(centres, 1, truth[..., None].expand(-1, -1, d)) + noise * torch.randn(groups, n, d, generator=g)
    return normalize(x), truth, centres


def purity(assignments, truth, k):
    total = 0
    for c in range(assignments.max() + 1):
        members = truth[assignments == c]
        if len(members):
            total += torch.bincount(members, minlength=k).max().item()
    return total / len(truth)


def test_recovers_separated_clusters():
    x, truth, _ = clustered()
    result = spherical_kmeans(x, 10)
    assert result.codebook.shape == (3, 10, 32)
    assert torch.allclose(result.codebook.norm(dim=-1), torch.ones(3, 10), atol=1e-5)
    for gi in range(3):
        assert purity(result.assignments[gi], truth[gi], 10) > 0.98
    assert (result.objective > 0.95).all()


def test_deterministic_under_seed():
    x, _, _ = clustered()
    a = spherical_kmeans(x, 8, KMeansConfig(seed=3))
    b = spherical_kmeans(x, 8, KMeansConfig(seed=3))
    assert torch.equal(a.assignments, b.assignments) and torch.equal(a.codebook, b.codebook)
    c = spherical_kmeans(x, 8, KMeansConfig(seed=4, max_iters=0))
    d = spherical_kmeans(x, 8, KMeansConfig(seed=3, max_iters=0))
    assert not torch.equal(c.codebook, d.codebook)  # the seed is used


def test_round_trip_and_consistency():
    x, _, _ = clustered(groups=2)
    km = SphericalKMeans(10)
    objective = km.fit(x)
    idx = km.encode(x)
    decoded = km.decode(idx)
    assert torch.equal(decoded, torch.gather(km.codebook, 1, idx[..., None].expand(-1, -1, 32)))
    # The objective is the mean cosine of each input to its decoded centre.
    assert torch.allclose((decoded * x).sum(-1).mean(1), objective, atol=1e-5)
    # 2D input = one group.
    km2 = SphericalKMeans(5)
    km2.fit(x[0])
    assert km2.encode(x[0]).shape == (600,)
    assert km2.decode(km2.encode(x[0])).shape == (600, 32)


def test_lloyd_improves_over_seeding():
    x, _, _ = clustered(noise=0.4, k=20)
    seeded = spherical_kmeans(x, 20, KMeansConfig(max_iters=0))
    fitted = spherical_kmeans(x, 20)
    assert (fitted.objective >= seeded.objective - 1e-6).all()
    assert fitted.objective.mean() > seeded.objective.mean()


def test_random_init_and_kmeanspp_both_work():
    x, _, _ = clustered()
    plus = spherical_kmeans(x, 10, KMeansConfig(init="kmeans++")).objective
    rand = spherical_kmeans(x, 10, KMeansConfig(init="random")).objective
    assert rand.mean() > 0.75  # random seeding may merge clusters; it must still run to a sane optimum
    assert plus.mean() >= rand.mean()


def test_duplicates_and_k_equals_n_leave_no_empty_cluster():
    x = normalize(torch.randn(1, 5, 8)).repeat(1, 4, 1)  # 20 points, 5 distinct
    result = spherical_kmeans(x, 5)
    assert torch.allclose(result.objective, torch.ones(1), atol=1e-5)
    y = normalize(torch.randn(1, 12, 8))
    full = spherical_kmeans(y, 12)
    assert len(torch.unique(full.assignments)) == 12
    assert torch.allclose(full.objective, torch.ones(1), atol=1e-5)


def test_empty_clusters_are_reseeded_onto_worst_fit_points():
    from vqff_ns.quantize.kmeans import _reseed_empty

    x = normalize(torch.randn(1, 30, 8, generator=torch.Generator().manual_seed(2)))
    centres = x[:, :4].clone()
    centres[0, 3] = centres[0, 0]  # a duplicate centre: it wins no points and is empty
    idx, best = assign(x, centres)
    counts = torch.bincount(idx[0], minlength=4)[None]
    assert counts[0, 3] == 0
    _reseed_empty(centres, counts, x, best)
    worst = int(best[0].argmin())
    assert torch.equal(centres[0, 3], x[0, worst])  # moved onto the input its centre fits worst
    assert len(torch.unique(assign(x, centres)[0])) == 4
    # And through the public function: k-means on duplicated points with random seeding ends with no empty cluster.
    dup = normalize(torch.randn(1, 6, 8, generator=torch.Generator().manual_seed(3))).repeat(1, 5, 1)
    result = spherical_kmeans(dup, 6, KMeansConfig(init="random", seed=0))
    assert len(torch.unique(result.assignments)) == 6


def test_chunked_assignment_equals_unchunked():
    x, _, centres = clustered()
    a, sa = assign(x, centres, max_block_elements=1 << 30)
    b, sb = assign(x, centres, max_block_elements=7)
    assert torch.equal(a, b) and torch.allclose(sa, sb)


def test_num_clusters_and_errors():
    assert num_clusters(1000, 0.05) == 50
    assert num_clusters(10, 0.05) == 1
    assert num_clusters(21, 0.05) == 2
    with pytest.raises(ValueError, match="alpha"):
        num_clusters(10, 0.0)
    with pytest.raises(ValueError, match="k must be"):
        spherical_kmeans(torch.randn(4, 3), 5)
    with pytest.raises(ValueError, match="no vectors"):
        spherical_kmeans(torch.randn(1, 0, 3), 1)
    with pytest.raises(ValueError, match="init"):
        KMeansConfig(init="bogus")  # type: ignore[arg-type]
    with pytest.raises(RuntimeError, match="not fitted"):
        SphericalKMeans(3).encode(torch.randn(4, 3))


def test_faiss_backend_matches_torch_objective():
    pytest.importorskip("faiss")
    x, _, _ = clustered()
    ours = spherical_kmeans(x, 10)
    theirs = spherical_kmeans(x, 10, KMeansConfig(backend="faiss"))
    assert torch.allclose(ours.objective, theirs.objective, atol=0.02)


def test_faiss_missing_is_a_clear_error(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "faiss", None)  # as on a machine without faiss-cpu (the dev extras bring it)
    with pytest.raises(ImportError, match="faiss-cpu"):
        spherical_kmeans(torch.randn(20, 4), 2, KMeansConfig(backend="faiss"))


@pytest.mark.gpu
def test_cuda_matches_cpu_objective_and_is_deterministic():
    x, _, _ = clustered(groups=4, n=4000, k=30)
    cpu = spherical_kmeans(x, 30)
    gpu = spherical_kmeans(x.cuda(), 30)
    gpu2 = spherical_kmeans(x.cuda(), 30)
    assert torch.equal(gpu.assignments, gpu2.assignments)
    # Compare objectives, not raw indices (seeding draws differ across devices, ties flip).
    assert torch.allclose(cpu.objective, gpu.objective.cpu(), atol=0.01)


# ---------------------------------------------------------------------- k-means|| seeding
def test_kmeans_parallel_recovers_separated_clusters_through_its_own_path(monkeypatch):
    calls = _record_greedy_calls(monkeypatch)
    x, truth, _ = clustered(n=2000)
    result = spherical_kmeans(x, 10, KMeansConfig(init="kmeans||"))
    # One greedy pass over the weighted candidates (about rounds x oversampling x K of them), not over the points.
    assert len(calls) == 1 and calls[0][0] == 3 and calls[0][2] and 10 <= calls[0][1] < 2000 // 4
    for gi in range(3):
        assert purity(result.assignments[gi], truth[gi], 10) > 0.98
    assert (result.objective > 0.95).all()
    again = spherical_kmeans(x, 10, KMeansConfig(init="kmeans||"))
    assert torch.equal(result.codebook, again.codebook)  # deterministic under the seed
    other = spherical_kmeans(x, 10, KMeansConfig(init="kmeans||", seed=1, max_iters=0))
    assert not torch.equal(spherical_kmeans(x, 10, KMeansConfig(init="kmeans||", max_iters=0)).codebook, other.codebook)


def test_kmeans_parallel_is_on_par_with_kmeanspp_on_overlapping_clusters():
    x, _, _ = clustered(groups=2, k=60, n=3000, d=16, noise=0.5, seed=5)
    plus = spherical_kmeans(x, 40, KMeansConfig(init="kmeans++")).objective
    parallel = spherical_kmeans(x, 40, KMeansConfig(init="kmeans||")).objective
    assert torch.allclose(parallel, plus, atol=0.01)


def _record_greedy_calls(monkeypatch) -> list[tuple[int, int, bool]]:
    """Records (groups, points, weighted) of each greedy k-means++ call."""
    from vqff_ns.quantize import kmeans

    calls, greedy = [], kmeans._seed_kmeanspp

    def recording(x, k, generator, weights=None):
        calls.append((x.shape[0], x.shape[1], weights is not None))
        return greedy(x, k, generator, weights)

    monkeypatch.setattr(kmeans, "_seed_kmeanspp", recording)
    return calls


def test_kmeans_parallel_falls_back_to_greedy_where_it_would_not_be_smaller(monkeypatch):
    # n below 2 x the expected candidates: the same draws and centres as k-means++.
    x, _, _ = clustered(n=100)
    plus = spherical_kmeans(x, 10, KMeansConfig(init="kmeans++"))
    calls = _record_greedy_calls(monkeypatch)
    parallel = spherical_kmeans(x, 10, KMeansConfig(init="kmeans||"))
    assert calls == [(3, 100, False)] and torch.equal(plus.codebook, parallel.codebook)
    # A group of 5 distinct points (400 copies each) beside a normal one, K = 8: the rounds find at most 5 weighted
    # candidates there, so that group alone is seeded by greedy k-means++ over its points; no empty cluster remains.
    calls.clear()
    gen = torch.Generator().manual_seed(1)
    dup = normalize(torch.randn(1, 5, 8, generator=gen)).repeat(1, 400, 1)
    x2 = torch.cat([normalize(torch.randn(1, 2000, 8, generator=gen)), dup])
    result = spherical_kmeans(x2, 8, KMeansConfig(init="kmeans||"))
    weighted, plain = [c for c in calls if c[2]], [c for c in calls if not c[2]]
    assert plain == [(1, 2000, False)]  # the duplicated group, over its points
    assert len(weighted) == 1 and weighted[0][0] == 1 and weighted[0][1] < 2000 // 4  # the other, its candidates
    assert len(torch.unique(result.assignments[1])) == 5  # 5 distinct points: 5 centres used, 3 empty re-seeded ones
    assert result.objective[1] == pytest.approx(1.0, abs=1e-5)


def test_weighted_greedy_seeding_never_draws_a_point_of_weight_zero():
    from vqff_ns.quantize.kmeans import _seed_kmeanspp

    g = torch.Generator().manual_seed(0)
    heavy = normalize(torch.randn(2, 6, 8, generator=g))
    outliers = normalize(torch.randn(2, 30, 8, generator=g))  # far more numerous, and weightless
    x = torch.cat([heavy, outliers], dim=1)
    weights = torch.cat([torch.full((2, 6), 5.0), torch.zeros(2, 30)], dim=1)
    for seed in range(5):
        centres = _seed_kmeanspp(x, 6, torch.Generator().manual_seed(seed), weights=weights)
        # Each centre is one of the weighted points, and all 6 of them are picked (distance 0 once chosen).
        match = (torch.cdist(centres, heavy) < 1e-6).sum(dim=2)
        assert torch.equal(match, torch.ones(2, 6, dtype=torch.long))


def test_kmeans_parallel_settings_are_checked_and_recorded_only_where_used():
    from vqff_ns.quantize.stages import QUANTIZER_PRESETS, QuantizerConfig, quantizer_config_from_dict

    for bad in ({"parallel_rounds": 0}, {"parallel_rounds": 1.5}, {"parallel_oversampling": 0.0}):
        with pytest.raises(ValueError, match="parallel"):
            KMeansConfig(init="kmeans||", **bad)
    with pytest.raises(ValueError, match="kmeans\\|\\|"):
        KMeansConfig(init="kmeans+")  # type: ignore[arg-type]
    # The paper preset's files record no k-means|| settings (the same bytes as before they existed)...
    assert "parallel_rounds" not in QUANTIZER_PRESETS["paper"].to_dict()["kmeans"]
    # ...while a k-means|| file records them and reads back the same config.
    config = QuantizerConfig(kmeans=KMeansConfig(init="kmeans||", parallel_rounds=3, parallel_oversampling=0.5))
    recorded = config.to_dict()
    assert recorded["kmeans"]["parallel_rounds"] == 3 and recorded["kmeans"]["parallel_oversampling"] == 0.5
    assert quantizer_config_from_dict(recorded) == config
    assert quantizer_config_from_dict(QuantizerConfig().to_dict()) == QuantizerConfig()  # the defaults: k-means||
    assert QuantizerConfig().to_dict()["kmeans"]["parallel_rounds"] == 5
    assert quantizer_config_from_dict(QUANTIZER_PRESETS["paper"].to_dict()) == QUANTIZER_PRESETS["paper"]


@pytest.mark.gpu
def test_kmeans_parallel_on_cuda_matches_cpu_objective_and_is_deterministic():
    x, _, _ = clustered(groups=4, n=4000, k=30)
    config = KMeansConfig(init="kmeans||")
    cpu = spherical_kmeans(x, 30, config)
    gpu, gpu2 = (spherical_kmeans(x.cuda(), 30, config) for _ in range(2))
    assert torch.equal(gpu.assignments, gpu2.assignments)
    assert torch.allclose(cpu.objective, gpu.objective.cpu(), atol=0.01)


def test_ordered_centre_sums_match_scatter_add():
    """The CUDA path's atomics-free centre sums (run here on CPU tensors) against scatter_add_, with empty centres."""
    from vqff_ns.quantize.kmeans import _centre_sums

    g = torch.Generator().manual_seed(5)
    x = torch.randn(3, 200, 16, generator=g)
    indices = torch.randint(0, 9, (3, 200), generator=g)  # centres 9..11 stay empty
    sums, counts = _centre_sums(x, indices, 12, ordered=True)
    reference, reference_counts = _centre_sums(x, indices, 12, ordered=False)
    torch.testing.assert_close(sums, reference, atol=1e-5, rtol=1e-5)
    assert torch.equal(counts, reference_counts) and int(counts[:, 9:].sum()) == 0
    assert torch.equal(sums[:, 9:], torch.zeros(3, 3, 16))

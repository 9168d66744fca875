"""Spherical k-means, batched over independent groups (the scales of one frame batch), pure torch.

Global quantization clusters the pooled local codebooks of a batch of frames, separately per scale. All scales of
a batch pool the same number of vectors (superpixels are shared across scales), so the M problems run as one
batched problem ``[G, n, D]``: assignment is a chunked batched matmul (memory stays bounded), the centre update is
a scatter on CPU and a sorted segment sum on CUDA (deterministic, unlike float atomics). Greedy k-means++ seeding (or
k-means||, for large pooled sets), empty clusters re-seeded with the worst-fit points, deterministic under a seed
on a given device.

Shaped like faiss / vector-quantize-pytorch: config apart from fitted state, ``fit(x) -> objective``,
``encode(x) -> indices``, ``decode(indices) -> vectors``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated, Literal

import torch
import tyro
from jaxtyping import Float, Int
from torch import Tensor

from vqff_ns.errors import DependencyError, InputError
from vqff_ns.quantize.local import normalize, sorted_segment_sums


@dataclass
class KMeansConfig:
    """Spherical k-means settings for global quantization."""

    max_iters: Annotated[int, tyro.conf.arg(name="kmeans-iters")] = 30
    """Maximum Lloyd iterations (0: the seeding alone)."""
    tol: Annotated[float, tyro.conf.arg(name="kmeans-tol")] = 1e-5
    """Stop when no group's mean cosine similarity improves by more than this between iterations (both backends;
    faiss stops each group on its own)."""
    init: Annotated[Literal["kmeans++", "kmeans||", "random"], tyro.conf.arg(name="kmeans-init")] = "kmeans++"
    """Seeding: greedy k-means++ (D^2 sampling on cosine distance; K sequential passes over all points), 'kmeans||'
    (scalable k-means++, Bahmani et al. 2012: a few rounds of oversampling by D^2, then greedy k-means++ over the
    weighted candidates; far fewer passes over the points, for large pooled sets) or k distinct random points."""
    parallel_rounds: Annotated[int, tyro.conf.arg(name="kmeans-parallel-rounds")] = 5
    """'kmeans||': rounds of oversampling."""
    parallel_oversampling: Annotated[float, tyro.conf.arg(name="kmeans-parallel-oversampling")] = 1.0
    """'kmeans||': candidates drawn per round, as a multiple of K (expected; fewer where a point's probability
    saturates at 1), so at most about rounds x this x K in all."""
    seed: Annotated[int, tyro.conf.arg(name="kmeans-seed", aliases=("--seed",))] = 0
    """Seed of the sampling generator; results are deterministic for a seed on a given device."""
    max_block_elements: Annotated[int, tyro.conf.arg(name="kmeans-max-block-elements")] = 1 << 25
    """Upper bound on elements of one [G, rows, K] similarity block (bounds memory; 2^25 floats = 128 MiB)."""
    backend: Annotated[Literal["torch", "faiss"], tyro.conf.arg(name="kmeans-backend")] = "torch"
    """'torch' (CPU or CUDA, wherever the data is) or 'faiss' (optional package, CPU)."""

    def __post_init__(self) -> None:
        if isinstance(self.max_iters, bool) or not isinstance(self.max_iters, int) or self.max_iters < 0:
            raise InputError(f"k-means max_iters (--kmeans-iters) must be an integer >= 0, got {self.max_iters!r}")
        if not math.isfinite(self.tol) or self.tol < 0:
            raise InputError(f"k-means tol must be a finite number >= 0, got {self.tol!r}")
        if self.max_block_elements < 1:
            raise InputError(f"k-means max_block_elements must be >= 1, got {self.max_block_elements!r}")
        if self.init not in ("kmeans++", "kmeans||", "random"):
            raise InputError(f"unknown k-means init {self.init!r}; use 'kmeans++', 'kmeans||' or 'random'")
        if (
            isinstance(self.parallel_rounds, bool)
            or not isinstance(self.parallel_rounds, int)
            or self.parallel_rounds < 1
        ):
            raise InputError(
                "k-means parallel_rounds (--kmeans-parallel-rounds) must be an integer >= 1, "
                f"got {self.parallel_rounds!r}"
            )
        if not math.isfinite(self.parallel_oversampling) or self.parallel_oversampling <= 0:
            raise InputError(
                "k-means parallel_oversampling (--kmeans-parallel-oversampling) must be a finite number > 0, "
                f"got {self.parallel_oversampling!r}"
            )
        if self.backend not in ("torch", "faiss"):
            raise InputError(f"unknown k-means backend {self.backend!r}; use 'torch' or 'faiss'")


@dataclass
class KMeansResult:
    """Fitted state of a batched spherical k-means."""

    codebook: Float[Tensor, "G K D"]
    """Unit-norm centres."""
    assignments: Int[Tensor, "G n"]
    """Index of each input's nearest centre (by cosine), consistent with ``codebook``."""
    objective: Float[Tensor, " G"]
    """Mean cosine similarity of each input to its centre, per group."""
    iterations: int
    """Lloyd iterations whose centres are returned (faiss: the most any group ran); below ``max_iters`` when the
    objective converged to within ``tol``."""


def num_clusters(pooled_size: int, alpha: float) -> int:
    """Codebook size of one global quantization: ``K = ceil(alpha * |C_pooled|)``, at least 1, at most n."""
    if not 0 < alpha <= 1:
        raise ValueError(f"alpha must be in (0, 1], got {alpha}")
    return max(1, min(pooled_size, math.ceil(alpha * pooled_size)))


def _rows_per_block(groups: int, k: int, n: int, max_block_elements: int) -> int:
    return max(1, min(n, max_block_elements // max(1, groups * k)))


def assign(
    x: Float[Tensor, "G n D"], codebook: Float[Tensor, "G K D"], max_block_elements: int = 1 << 25
) -> tuple[Int[Tensor, "G n"], Float[Tensor, "G n"]]:
    """Nearest centre by cosine similarity (inputs and centres unit-norm), in row blocks of bounded memory.

    Returns (indices [G, n], similarity to the chosen centre [G, n]).
    """
    g, n, _ = x.shape
    k = codebook.shape[1]
    rows = _rows_per_block(g, k, n, max_block_elements)
    indices = torch.empty(g, n, dtype=torch.long, device=x.device)
    best = torch.empty(g, n, dtype=x.dtype, device=x.device)
    codebook_t = codebook.transpose(1, 2)
    for start in range(0, n, rows):
        sims = torch.bmm(x[:, start : start + rows], codebook_t)
        best[:, start : start + rows], indices[:, start : start + rows] = sims.max(dim=2)
    return indices, best


def _centre_sums(
    x: Float[Tensor, "G n D"], indices: Int[Tensor, "G n"], k: int, ordered: bool | None = None
) -> tuple[Float[Tensor, "G K D"], Float[Tensor, "G K"]]:
    """Per group, the sum and count of the points assigned to each centre. ``ordered`` (default: on CUDA) sums with
    :func:`sorted_segment_sums` (gathers the points once: ``G n D`` extra values), else ``scatter_add_``."""
    g, n, d = x.shape
    if x.device.type == "cuda" if ordered is None else ordered:
        # Each centre's members summed in order (no float atomics: deterministic on CUDA, unlike scatter_add), one
        # gather of the points: memory-bound, where the one-hot matmul it replaces cost 2 n K D FLOPs per group.
        keys = (indices + torch.arange(g, device=x.device)[:, None] * k).reshape(-1)
        sums = sorted_segment_sums(x.reshape(1, g * n, d), g * k, keys).view(g, k, d)
    else:
        sums = torch.zeros(g, k, d, dtype=x.dtype, device=x.device)
        sums.scatter_add_(1, indices[..., None].expand(g, n, d), x)
    counts = torch.zeros(g, k, dtype=torch.long, device=x.device)
    counts.scatter_add_(1, indices, torch.ones_like(indices))
    return sums, counts


def _seed_kmeanspp(
    x: Float[Tensor, "G n D"], k: int, generator: torch.Generator, weights: Float[Tensor, "G n"] | None = None
) -> Float[Tensor, "G K D"]:
    """Greedy k-means++ (as scikit-learn): each step draws 2 + log(k) candidates by D^2 sampling and keeps the one
    that lowers the potential most. Plain k-means++ often merges clusters when within-cluster spread is not tiny;
    the extra candidates cost almost nothing since each step is one memory-bound [n, D] x [D, L] product.

    ``weights`` (k-means||'s candidates: the points each one stands for) weigh the sampling and the potential; a
    point of weight 0 is drawn only through the 1e-12 floor, i.e. once every weighted point coincides with a centre.
    None: all weigh 1 (the unweighted computation, unchanged)."""
    g, n, d = x.shape
    trials = 2 + int(math.log(k)) if k > 1 else 1
    centres = torch.empty(g, k, d, dtype=x.dtype, device=x.device)
    groups = torch.arange(g, device=x.device)
    if weights is None:
        first = torch.randint(n, (g,), generator=generator, device=x.device)
    else:
        first = torch.multinomial(weights, 1, generator=generator)[:, 0]
    centres[:, 0] = x[groups, first]
    # Cosine distance; proportional to squared Euclidean distance on the sphere, so this is D^2 sampling.
    dist = (1.0 - torch.bmm(x, centres[:, :1].transpose(1, 2))[..., 0]).clamp_min_(0.0)
    for j in range(1, k):
        # The tiny floor keeps multinomial defined when every point coincides with a centre.
        mass = dist if weights is None else dist * weights
        picks = torch.multinomial(mass + 1e-12, trials, replacement=True, generator=generator)  # [G, L]
        candidates = x[groups[:, None], picks]  # [G, L, D]
        cand_dist = (1.0 - torch.bmm(x, candidates.transpose(1, 2))).clamp_min_(0.0)  # [G, n, L]
        new_dist = torch.minimum(dist[..., None], cand_dist)
        potential = new_dist if weights is None else new_dist * weights[..., None]
        best = potential.sum(dim=1).argmin(dim=1)  # [G]
        centres[:, j] = candidates[groups, best]
        dist = new_dist[groups, :, best]
    return centres


def _seed_parallel(
    x: Float[Tensor, "G n D"], k: int, generator: torch.Generator, config: KMeansConfig
) -> Float[Tensor, "G K D"]:
    """k-means|| (Bahmani et al., *Scalable K-Means++*, 2012), batched over groups: one uniform first candidate,
    then ``parallel_rounds`` rounds that each keep every point independently with probability
    ``min(1, l * d(x) / sum d)`` (l = ``parallel_oversampling`` x K, d the cosine distance to the nearest candidate so
    far); each candidate is weighted by the points nearest to it, and greedy k-means++ over the weighted candidates
    picks the K seeds. Each round is one [n, D] x [D, <= ~l] product per group (compute-bound, chunked) instead of
    the ~l memory-bound passes of k-means++, so seeding costs about ``rounds x oversampling`` Lloyd assignments plus a
    greedy k-means++ over at most ~``rounds x oversampling x K`` points. Falls back to greedy k-means++ over all points
    when that would not be smaller (n below ~2x the expected candidates); a group left with fewer than K weighted
    candidates (fewer than K distinct points) is seeded by greedy k-means++ over its own points."""
    g, n, d = x.shape
    ell = config.parallel_oversampling * k
    if n < 2 * (1 + config.parallel_rounds * ell):
        return _seed_kmeanspp(x, k, generator)
    device = x.device
    groups = torch.arange(g, device=device)
    first = torch.randint(n, (g,), generator=generator, device=device)
    picked = [first[:, None]]  # per round: candidate indices [G, P] (padded with -1)
    dist = (1.0 - torch.bmm(x, x[groups, first][:, :, None])[..., 0]).clamp_min_(0.0)  # [G, n]
    nearest = torch.zeros(g, n, dtype=torch.long, device=device)  # column of the nearest candidate
    columns = 1
    for _ in range(config.parallel_rounds):
        potential = dist.sum(dim=1, keepdim=True)  # [G, 1]
        keep = torch.rand(g, n, generator=generator, device=device) * potential < ell * dist  # p = l d / sum d
        counts = keep.sum(dim=1)
        width = int(counts.max())
        if width == 0:
            break
        # The kept indices of each group, ascending, padded with -1 to the widest group; a pad is never nearest.
        order = torch.argsort((~keep).to(torch.int8), dim=1, stable=True)[:, :width]
        valid = torch.arange(width, device=device)[None] < counts[:, None]
        idx = torch.where(valid, order, -1)
        cands_t = x[groups[:, None], idx.clamp_min(0)].transpose(1, 2)  # [G, D, P]
        pad = ~valid[:, None, :]
        rows = _rows_per_block(g, width, n, config.max_block_elements)
        for start in range(0, n, rows):
            sims = torch.bmm(x[:, start : start + rows], cands_t).masked_fill_(pad, -math.inf)
            best, arg = sims.max(dim=2)
            new = (1.0 - best).clamp_min_(0.0)
            closer = new < dist[:, start : start + rows]
            dist[:, start : start + rows] = torch.where(closer, new, dist[:, start : start + rows])
            nearest[:, start : start + rows] = torch.where(closer, arg + columns, nearest[:, start : start + rows])
        picked.append(idx)
        columns += width
    indices = torch.cat(picked, dim=1)  # [G, C]
    counts = torch.zeros(g, columns, dtype=torch.long, device=device)  # integer counts: exact on CUDA too
    counts.scatter_add_(1, nearest, torch.ones_like(nearest))
    candidates = x[groups[:, None], indices.clamp_min(0)]  # pads: a copy of point 0, weight 0
    short = (counts > 0).sum(dim=1) < k  # a positive weight marks a distinct candidate
    if not bool(short.any()):
        return _seed_kmeanspp(candidates, k, generator, weights=counts.to(x.dtype))
    centres = torch.empty(g, k, d, dtype=x.dtype, device=device)
    if not bool(short.all()):
        centres[~short] = _seed_kmeanspp(candidates[~short], k, generator, weights=counts[~short].to(x.dtype))
    centres[short] = _seed_kmeanspp(x[short], k, generator)
    return centres


def _seed_random(x: Float[Tensor, "G n D"], k: int, generator: torch.Generator) -> Float[Tensor, "G K D"]:
    g, n, _ = x.shape
    picks = torch.stack([torch.randperm(n, generator=generator, device=x.device)[:k] for _ in range(g)])
    return torch.gather(x, 1, picks[..., None].expand(-1, -1, x.shape[2]))


def _reseed_empty(
    centres: Float[Tensor, "G K D"], counts: Int[Tensor, "G K"], x: Float[Tensor, "G n D"], best: Float[Tensor, "G n"]
) -> None:
    """Moves each empty centre onto a distinct worst-fit input of its group (in place)."""
    empty = counts == 0
    for gi in torch.nonzero(empty.any(dim=1))[:, 0].tolist():
        slots = torch.nonzero(empty[gi])[:, 0]
        worst = torch.topk(best[gi], k=min(slots.numel(), best.shape[1]), largest=False).indices
        centres[gi, slots[: worst.numel()]] = x[gi, worst]


FAISS_MIN_POINTS_PER_CENTROID = 1
"""faiss's minimum points per centre (default 39, with a warning below it): global quantization at alpha 0.05 has
about 20 pooled vectors per centre by design."""


def _fit_faiss(
    x: Float[Tensor, "G n D"], k: int, config: KMeansConfig, seeds: Float[Tensor, "G K D"]
) -> tuple[Float[Tensor, "G K D"], int]:
    """Lloyd iterations in faiss, started from our seeding (faiss alone seeds at random: worse optima).

    faiss has no tolerance, so it runs one iteration per call: each call reports the objective of the centres it
    started from, which gives the same stopping rule as the torch backend (stop once an iteration improves the mean
    cosine by no more than ``tol``; the centres of that iteration are returned, the extra update is dropped). All
    points are used (no subsampling: ``max_points_per_centroid`` >= n / k). Returns (centres, iterations: the
    largest count of any group).
    """
    try:
        import faiss
    except ImportError as e:
        raise DependencyError(
            "k-means backend 'faiss' is not installed: run `pip install faiss-cpu` (or use --kmeans-backend torch)"
        ) from e
    g, n, d = x.shape
    params = faiss.ClusteringParameters()
    params.niter = 1
    params.spherical = True
    params.seed = config.seed
    params.verbose = False
    params.min_points_per_centroid = FAISS_MIN_POINTS_PER_CENTROID
    params.max_points_per_centroid = max(1, -(-n // k))
    centres, most = [], 0
    for gi in range(g):
        data = x[gi].detach().float().cpu().contiguous().numpy()
        current = seeds[gi].detach().float().cpu().contiguous().numpy()
        previous_objective = None
        iterations = 0
        index = faiss.IndexFlatIP(d)
        if k < n:  # k == n: every point is its own centre already
            for step in range(1, config.max_iters + 1):
                clustering = faiss.Clustering(d, k, params)
                faiss.copy_array_to_vector(current.ravel(), clustering.centroids)
                clustering.train(data, index)
                stats = clustering.iteration_stats
                objective = stats.at(stats.size() - 1).obj / n  # mean cosine of the centres this call started from
                if previous_objective is not None and objective - previous_objective <= config.tol:
                    break  # `current` (after step - 1 updates) has converged; drop this call's update
                previous_objective = objective
                current = faiss.vector_float_to_array(clustering.centroids).reshape(k, d)
                iterations = step
        centres.append(torch.from_numpy(current.copy()))
        most = max(most, iterations)
    return normalize(torch.stack(centres).to(device=x.device, dtype=x.dtype)), most


def spherical_kmeans(x: Float[Tensor, "G n D"], k: int, config: KMeansConfig | None = None) -> KMeansResult:
    """Batched spherical k-means: G independent problems of n unit vectors each, K centres per problem.

    Args:
        x: inputs (normalized here); a 2D [n, D] input is treated as one group.
        k: centres per group, 1 <= k <= n.
        config: settings; defaults to ``KMeansConfig()``.
    """
    config = config or KMeansConfig()
    if x.ndim == 2:
        x = x[None]
    if x.ndim != 3:
        raise ValueError(f"k-means input must be [G, n, D] or [n, D], got {tuple(x.shape)}")
    g, n, _ = x.shape
    if n == 0:
        raise ValueError("k-means got no vectors to cluster")
    if not 1 <= k <= n:
        raise ValueError(f"k must be in [1, n={n}], got {k}")
    if not bool(torch.isfinite(x).all()):
        raise InputError(
            f"k-means input has {int((~torch.isfinite(x)).sum())} NaN/Inf values of {x.numel()}; vectors must be finite"
        )
    x = normalize(x.float())
    block = config.max_block_elements

    generator = torch.Generator(device=x.device)
    generator.manual_seed(config.seed)
    if config.init == "kmeans++":
        centres = _seed_kmeanspp(x, k, generator)
    elif config.init == "kmeans||":
        centres = _seed_parallel(x, k, generator, config)
    else:
        centres = _seed_random(x, k, generator)
    if config.backend == "faiss":
        centres, iterations = _fit_faiss(x, k, config, centres)
        indices, best = assign(x, centres, block)
        return KMeansResult(centres, indices, best.mean(dim=1), iterations)
    indices, best = assign(x, centres, block)
    objective = best.mean(dim=1)
    iterations = 0
    for iterations in range(1, config.max_iters + 1):  # noqa: B007 - the count is reported
        sums, counts = _centre_sums(x, indices, k)
        new_centres = torch.where(counts[..., None] > 0, normalize(sums), centres)
        _reseed_empty(new_centres, counts, x, best)
        centres = new_centres
        indices, best = assign(x, centres, block)
        new_objective = best.mean(dim=1)
        converged = bool((new_objective - objective).max() <= config.tol)
        objective = new_objective
        if converged:
            break
    return KMeansResult(centres, indices, objective, iterations)


class SphericalKMeans:
    """A spherical k-means quantizer: config kept apart from fitted state (faiss-style)."""

    def __init__(self, num_clusters: int, config: KMeansConfig | None = None) -> None:
        self.num_clusters = num_clusters
        self.config = config or KMeansConfig()
        self.codebook: Float[Tensor, "G K D"] | None = None

    def fit(self, x: Float[Tensor, "G n D"]) -> Float[Tensor, " G"]:
        """Fits the codebook; returns the objective (mean cosine similarity per group)."""
        result = spherical_kmeans(x, self.num_clusters, self.config)
        self.codebook = result.codebook
        return result.objective

    def _fitted(self) -> Float[Tensor, "G K D"]:
        if self.codebook is None:
            raise RuntimeError("SphericalKMeans is not fitted: call fit(x) first")
        return self.codebook

    def encode(self, x: Float[Tensor, "G n D"]) -> Int[Tensor, "G n"]:
        """Index of the nearest centre of each input."""
        squeeze = x.ndim == 2
        x = normalize((x[None] if squeeze else x).float())
        indices, _ = assign(x, self._fitted(), self.config.max_block_elements)
        return indices[0] if squeeze else indices

    def decode(self, indices: Int[Tensor, "G n"]) -> Float[Tensor, "G n D"]:
        """Centres for indices."""
        codebook = self._fitted()
        if indices.ndim == 1:
            return codebook[0, indices]
        return torch.gather(codebook, 1, indices[..., None].expand(-1, -1, codebook.shape[2]))

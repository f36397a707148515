"""Scenario ensembles: initial state ``x_0``, reference ``r`` and plant parameters ``theta``
(paper, Section 3: the expectation over ``x_0`` and ``r`` in eq. (8)).

The ensemble cost is the sample mean over the scenarios. They come either as a full
grid over given values of named variables (the paper's ``X_0 x R``) or as random
samples with an explicit seed. A user-supplied ``build(point) -> (x0, r)`` maps one
point (a mapping from variable name to value) to the plant's initial state and the
reference parameters, so any plant fits without special cases.

Plant parameters (model uncertainty) are variables like the others: the names given as
``params=`` are also recorded as the scenario's plant parameters, so a robust design is
a bigger ensemble. Parameters a scenario does not name take the plant's nominal values
(:class:`ctpg.model.problem.PlantParameters`).
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Callable, Mapping, Sequence

import jax
import numpy as np

from ctpg.errors import ScenarioError
from ctpg.model.checks import invalid

Build = Callable[[Mapping[str, float]], tuple[Sequence[float], Sequence[float]]]


@dataclasses.dataclass(frozen=True, eq=False)
class Scenarios:
    """A fixed ensemble: ``x0`` of shape ``(N, n_x)``, ``r`` of shape ``(N, n_r)``.

    ``labels`` maps each variable name to its ``(N,)`` values, for reports and for
    picking scenarios (:meth:`select`); ``params`` maps plant-parameter names to their
    ``(N,)`` values; ``build`` (if known) makes a new scenario from a point (:meth:`at`).
    """

    x0: np.ndarray
    r: np.ndarray
    labels: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
    params: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
    build: Build | None = None

    def __post_init__(self) -> None:
        x0 = np.atleast_2d(np.asarray(self.x0, dtype=float))
        r = np.asarray(self.r, dtype=float)
        if r.ndim == 1:
            r = r[:, None]
        if x0.shape[0] != r.shape[0]:
            raise ScenarioError(f"x0 has {x0.shape[0]} scenarios but r has {r.shape[0]}")
        if not (np.all(np.isfinite(x0)) and np.all(np.isfinite(r))):
            raise ScenarioError("x0 and r must be finite")
        n = x0.shape[0]
        labels = {k: np.asarray(v, float) for k, v in self.labels.items()}
        params = {k: np.asarray(v, float) for k, v in self.params.items()}
        params = {k: np.full(n, float(v)) if v.ndim == 0 else v for k, v in params.items()}  # one value for all
        for what, table in (("label", labels), ("plant parameter", params)):
            for k, v in table.items():
                if v.shape != (n,):
                    raise ScenarioError(f"{what} {k!r} has {v.size} values for {n} scenarios")
        for k, v in params.items():
            if not np.all(np.isfinite(v)):
                raise ScenarioError(f"plant parameter {k!r} has non-finite values")
        object.__setattr__(self, "x0", x0)
        object.__setattr__(self, "r", r)
        object.__setattr__(self, "labels", labels)
        object.__setattr__(self, "params", params)

    def __len__(self) -> int:
        return int(self.x0.shape[0])

    def arrays(self, dtype: np.dtype | str) -> tuple[jax.Array, jax.Array]:
        """``(x0, r)`` as JAX arrays of ``dtype``, ready for ``vmap``."""
        import jax.numpy as jnp

        return jnp.asarray(self.x0, dtype), jnp.asarray(self.r, dtype)

    def subset(self, index: Sequence[int] | np.ndarray) -> Scenarios:
        """The scenarios at ``index``, in that order."""
        idx = np.asarray(index, dtype=int)
        return Scenarios(self.x0[idx], self.r[idx], {k: v[idx] for k, v in self.labels.items()},
                         {k: v[idx] for k, v in self.params.items()}, self.build)

    def point(self, j: int) -> dict[str, float]:
        """The labelled variables of scenario ``j``."""
        return {k: float(v[j]) for k, v in self.labels.items()}

    def with_params(self, values: Mapping[str, float]) -> Scenarios:
        """A copy in which every scenario has the plant parameters ``values`` (others kept)."""
        params = {**self.params, **{k: np.full(len(self), float(v)) for k, v in values.items()}}
        labels = {**self.labels, **{k: np.full(len(self), float(v)) for k, v in values.items() if k in self.labels}}
        return Scenarios(self.x0, self.r, labels, params, self.build)

    def with_sampled_params(self, ranges: Mapping[str, tuple[float, float]], copies: int, seed: int) -> Scenarios:
        """Each scenario ``copies`` times (consecutively), every copy with its own plant parameters
        drawn uniformly in ``ranges`` (name -> ``(low, high)``) by ``numpy`` generator ``seed``:
        a robust-design ensemble over model uncertainty. The drawn values are labels too."""
        if copies < 1:
            raise invalid(ScenarioError, "with_sampled_params", "copies", "must be >= 1", copies)
        for name, (lo, hi) in ranges.items():
            if not lo < hi:
                raise invalid(ScenarioError, "with_sampled_params", name, "the range needs low < high", (lo, hi))
        rep = self.subset(np.repeat(np.arange(len(self)), copies))
        rng = np.random.default_rng(seed)
        drawn = {k: rng.uniform(lo, hi, size=len(rep)) for k, (lo, hi) in ranges.items()}
        return Scenarios(rep.x0, rep.r, {**rep.labels, **drawn}, {**rep.params, **drawn}, self.build)

    def select(self, point: Mapping[str, float]) -> Scenarios:
        """The scenarios whose labels equal ``point`` (a subset of the labels may be given).

        When none matches and every label is given, the scenario is built with
        :attr:`build` (a point off the grid). Raises :class:`ScenarioError` naming an
        unknown label, or the values available when nothing matches.
        """
        unknown = sorted(set(point) - set(self.labels))
        if unknown:
            raise ScenarioError(f"unknown scenario label(s) {unknown}; labels: {', '.join(self.labels) or 'none'}")
        keep = np.ones(len(self), bool)
        for k, v in point.items():
            keep &= np.isclose(self.labels[k], float(v), rtol=1e-12, atol=1e-12)
        if keep.any():
            return self.subset(np.flatnonzero(keep))
        if self.build is not None and set(point) == set(self.labels):
            pt = {k: float(v) for k, v in point.items()}
            params = {k: [pt[k]] if k in pt else v[:1] for k, v in self.params.items()}
            x0, r = self.build(pt)
            return Scenarios(np.array([x0], float), np.array([r], float), {k: [v] for k, v in pt.items()}, params, self.build)
        avail = "; ".join(f"{k} in {sorted(set(np.round(v, 12).tolist()))}" for k, v in self.labels.items())
        hint = "" if self.build is None else f" (give every label, {', '.join(self.labels)}, for a point off the grid)"
        raise ScenarioError(f"no scenario has {dict(point)}: {avail}{hint}")

    # ------------------------------------------------------------- builders
    @classmethod
    def grid(cls, axes: Mapping[str, Sequence[float]], build: Build, *, params: Sequence[str] = ()) -> Scenarios:
        """Full grid over ``axes``; the first axis varies slowest (outermost).

        The axes named in ``params`` are plant parameters as well as labels.
        """
        if not axes:
            raise ScenarioError("grid: no axes given")
        for name, values in axes.items():
            if len(values) == 0:
                raise invalid(ScenarioError, "grid", name, "the grid axis is empty", list(values))
        names = list(axes)
        points = [dict(zip(names, combo)) for combo in itertools.product(*(axes[n] for n in names))]
        return cls._from_points(points, build, params)

    @classmethod
    def sample(
        cls,
        n: int,
        ranges: Mapping[str, tuple[float, float]],
        build: Build,
        seed: int,
        *,
        params: Sequence[str] = (),
        start: int = 0,
        stop: int | None = None,
    ) -> Scenarios:
        """``n`` points drawn uniformly in ``ranges`` with ``numpy`` generator ``seed``;
        the names in ``params`` are plant parameters as well as labels.

        ``start``/``stop`` give points ``start..stop-1`` of those ``n`` alone, the same numbers
        as the whole draw (each range is drawn in turn from one PCG64 stream, and the stream is
        advanced to the window), so a large sample is drawn chunk by chunk in O(chunk) memory."""
        stop = n if stop is None else stop
        if n < 1:
            raise ScenarioError(f"sample: n must be >= 1, got {n}")
        if not 0 <= start < stop <= n:
            raise ScenarioError(f"sample: the window [{start}, {stop}) is not inside [0, {n})")
        for name, (lo, hi) in ranges.items():
            if not lo < hi:
                raise ScenarioError(f"sample: range of {name!r} has lower >= upper ({lo}, {hi})")
        cols = {}
        for k, (name, (lo, hi)) in enumerate(ranges.items()):
            stream = np.random.PCG64(seed)  # np.random.default_rng(seed)'s bit generator
            stream.advance(k * n + start)  # one 64-bit draw per uniform double
            cols[name] = np.random.Generator(stream).uniform(lo, hi, size=stop - start)
        points = [{k: float(v[i]) for k, v in cols.items()} for i in range(stop - start)]
        return cls._from_points(points, build, params)

    @classmethod
    def _from_points(cls, points: list[dict[str, float]], build: Build, params: Sequence[str]) -> Scenarios:
        missing = sorted(set(params) - set(points[0]))
        if missing:
            raise ScenarioError(f"plant parameter(s) {missing} are not among the variables {list(points[0])}")
        x0s, rs = zip(*(build(pt) for pt in points))
        labels = {k: np.array([pt[k] for pt in points], dtype=float) for k in points[0]}
        return cls(np.array(x0s, dtype=float), np.array(rs, dtype=float), labels,
                   {k: labels[k] for k in params}, build)

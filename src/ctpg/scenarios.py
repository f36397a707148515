"""Scenario ensembles: pairs (initial state ``x_0``, reference ``r``) (paper, Section 3).

The ensemble cost is the sample mean over these pairs. They come either as a full
grid over given values of named variables (the paper's ``X_0 x R``) or as random
samples with an explicit seed. A user-supplied ``build(point) -> (x0, r)`` maps
one point (a mapping from variable name to value) to the plant's initial state and
the reference parameters, so any plant fits without special cases.
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Callable, Mapping, Sequence

import jax
import numpy as np

Build = Callable[[Mapping[str, float]], tuple[Sequence[float], Sequence[float]]]


class ScenarioError(ValueError):
    """Bad scenario definition; the message names the offending variable."""


@dataclasses.dataclass(frozen=True, eq=False)
class Scenarios:
    """A fixed ensemble: ``x0`` of shape ``(N, n_x)``, ``r`` of shape ``(N, n_r)``.

    ``labels`` maps each variable name to its ``(N,)`` values, for reports.
    """

    x0: np.ndarray
    r: np.ndarray
    labels: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        x0 = np.atleast_2d(np.asarray(self.x0, dtype=float))
        r = np.asarray(self.r, dtype=float)
        if r.ndim == 1:
            r = r[:, None]
        if x0.shape[0] != r.shape[0]:
            raise ScenarioError(f"x0 has {x0.shape[0]} scenarios but r has {r.shape[0]}")
        if not (np.all(np.isfinite(x0)) and np.all(np.isfinite(r))):
            raise ScenarioError("x0 and r must be finite")
        for k, v in self.labels.items():
            if len(v) != x0.shape[0]:
                raise ScenarioError(f"label {k!r} has {len(v)} values for {x0.shape[0]} scenarios")
        object.__setattr__(self, "x0", x0)
        object.__setattr__(self, "r", r)

    def __len__(self) -> int:
        return int(self.x0.shape[0])

    def arrays(self, dtype: np.dtype | str) -> tuple[jax.Array, jax.Array]:
        """``(x0, r)`` as JAX arrays of ``dtype``, ready for ``vmap``."""
        import jax.numpy as jnp

        return jnp.asarray(self.x0, dtype), jnp.asarray(self.r, dtype)

    def subset(self, index: Sequence[int] | np.ndarray) -> "Scenarios":
        """The scenarios at ``index``, in that order."""
        idx = np.asarray(index, dtype=int)
        return Scenarios(self.x0[idx], self.r[idx], {k: np.asarray(v)[idx] for k, v in self.labels.items()})

    def point(self, j: int) -> dict[str, float]:
        """The labelled variables of scenario ``j``."""
        return {k: float(v[j]) for k, v in self.labels.items()}

    # ------------------------------------------------------------- builders
    @classmethod
    def grid(cls, axes: Mapping[str, Sequence[float]], build: Build) -> "Scenarios":
        """Full grid over ``axes``; the first axis varies slowest (outermost)."""
        if not axes:
            raise ScenarioError("grid: no axes given")
        for name, values in axes.items():
            if len(values) == 0:
                raise ScenarioError(f"grid: axis {name!r} has no values")
        names = list(axes)
        points = [dict(zip(names, combo)) for combo in itertools.product(*(axes[n] for n in names))]
        return cls._from_points(points, build)

    @classmethod
    def sample(
        cls,
        n: int,
        ranges: Mapping[str, tuple[float, float]],
        build: Build,
        seed: int,
    ) -> "Scenarios":
        """``n`` points drawn uniformly in ``ranges`` with ``numpy`` generator ``seed``."""
        if n < 1:
            raise ScenarioError(f"sample: n must be >= 1, got {n}")
        for name, (lo, hi) in ranges.items():
            if not lo < hi:
                raise ScenarioError(f"sample: range of {name!r} has lower >= upper ({lo}, {hi})")
        rng = np.random.default_rng(seed)
        cols = {name: rng.uniform(lo, hi, size=n) for name, (lo, hi) in ranges.items()}
        points = [{k: float(v[i]) for k, v in cols.items()} for i in range(n)]
        return cls._from_points(points, build)

    @classmethod
    def _from_points(cls, points: list[dict[str, float]], build: Build) -> "Scenarios":
        x0s, rs = zip(*(build(pt) for pt in points))
        labels = {k: np.array([pt[k] for pt in points], dtype=float) for k in points[0]}
        return cls(np.array(x0s, dtype=float), np.array(rs, dtype=float), labels)

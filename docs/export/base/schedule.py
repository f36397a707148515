"""A gain schedule exported by ctpg: the NumPy evaluator of a trained policy.

``ctpg export`` copies this file, byte for byte, as ``schedule.py`` beside ``schedule.json``, which
holds the policy (its layers, weights, input scaling and output bounds), the scheduling variables and
the gains with their units, and the formula the layers implement. The two files need only Python and
NumPy (no JAX, no ctpg). With both in the working folder::

    from schedule import GAINS, INPUTS, gains

    K = gains([[...], ...])  # raw scheduling variables (N, len(INPUTS)), in the order INPUTS -> (N, len(GAINS))

``gains`` also takes one point, shape ``(len(INPUTS),)``, and returns ``(len(GAINS),)``. ``INPUTS``,
``GAINS``, ``N_INPUTS``, ``N_GAINS``, ``UNITS`` and ``SPEC`` (the policy's layers) are read from
``schedule.json`` when first used (importing this file reads nothing);
``load(path)`` gives the ``gains`` of another ``schedule.json``.

Inside ctpg this file is the module ``ctpg.signoff.exported_schedule``: the export checks the schedule
against the network with this same :func:`evaluator` before it writes the files.
"""

import json
from pathlib import Path

import numpy as np

#: The format of ``schedule.json`` that this file reads.
SCHEMA = "ctpg-schedule/1"
#: The ``schedule.json`` beside this file, which :func:`gains` evaluates.
SCHEDULE_JSON = Path(__file__).with_name("schedule.json")

ACTIVATIONS = {
    "tanh": np.tanh,
    "relu": lambda z: np.maximum(z, 0.0),
    "sigmoid": lambda z: 1.0 / (1.0 + np.exp(-z)),
    "softplus": lambda z: np.logaddexp(0.0, z),
    "elu": lambda z: np.where(z > 0, z, np.expm1(np.minimum(z, 0.0))),
    "identity": lambda z: z,
    "linear": lambda z: z,
}


def layer(spec, x):
    """``x``: (N, n_in) -> (N, n_out) for one layer description (``schedule.json``'s ``"policy"``, nested)."""
    kind = spec["layer"]
    if kind == "normalised":
        return layer(spec["inner"], x / np.asarray(spec["scale"], float))
    if kind == "bounded":
        z = layer(spec["inner"], x)
        lo, hi = np.asarray(spec["lower"], float), np.asarray(spec["upper"], float)
        return lo + (hi - lo) * (1.0 / (1.0 + np.exp(-z)))
    if kind == "mlp":
        for W, b, act in zip(spec["weights"], spec["biases"], spec["activations"]):
            x = ACTIVATIONS[act](x @ np.asarray(W, float).T + np.asarray(b, float))
        return x
    if kind == "linear":
        z = x @ np.asarray(spec["W"], float).T
        return z if spec["b"] is None else z + np.asarray(spec["b"], float)
    if kind == "constant":
        return np.broadcast_to(np.asarray(spec["values"], float), (x.shape[0], len(spec["values"]))).copy()
    raise ValueError(f"unknown layer {kind!r}")


def evaluator(spec, inputs):
    """The ``gains`` function of the policy ``spec`` on the scheduling variables named ``inputs`` (in order)."""
    names = tuple(inputs)

    def gains(x_in):
        """The gains at raw scheduling variables ``x_in``: shape (N, n_inputs) -> (N, n_gains), or (n_inputs,) -> (n_gains,)."""
        x = np.asarray(x_in, dtype=float)
        one = x.ndim == 1
        x = np.atleast_2d(x)
        if x.ndim != 2 or x.shape[1] != len(names):
            raise ValueError(f"inputs must have shape (N, {len(names)}) ({', '.join(names)}), got {np.shape(x_in)}")
        K = layer(spec, x)
        return K[0] if one else K

    return gains


def read(path=SCHEDULE_JSON):
    """The contents of the ``schedule.json`` at ``path``, checked to be of :data:`SCHEMA`."""
    data = json.loads(Path(path).read_text())
    if data.get("schema") != SCHEMA:
        raise ValueError(f"{path}: not a {SCHEMA} file (schema {data.get('schema')!r})")
    return data


def load(path=SCHEDULE_JSON):
    """The ``gains`` function of the schedule in the ``schedule.json`` at ``path``."""
    data = read(path)
    return evaluator(data["policy"], [i["name"] for i in data["inputs"]])


_loaded = {}


def _schedule():
    """The schedule beside this file, read once."""
    if not _loaded:
        data = read(SCHEDULE_JSON)
        _loaded.update(
            SPEC=data["policy"], INPUTS=tuple(i["name"] for i in data["inputs"]), GAINS=tuple(g["name"] for g in data["gains"]),
            UNITS={e["name"]: e["unit"] for e in (*data["inputs"], *data["gains"])})
        _loaded.update(N_INPUTS=len(_loaded["INPUTS"]), N_GAINS=len(_loaded["GAINS"]))
        _loaded["gains"] = evaluator(_loaded["SPEC"], _loaded["INPUTS"])
    return _loaded


def gains(inputs):
    """The gains of ``schedule.json`` at raw scheduling variables ``inputs``: shape (N, len(INPUTS)) -> (N, len(GAINS)),
    or (len(INPUTS),) -> (len(GAINS),)."""
    return _schedule()["gains"](inputs)


def __getattr__(name):
    """``INPUTS``, ``GAINS``, ``N_INPUTS``, ``N_GAINS``, ``UNITS`` and ``SPEC``, read from ``schedule.json`` when first asked for."""
    if name in ("SPEC", "INPUTS", "GAINS", "N_INPUTS", "N_GAINS", "UNITS"):
        return _schedule()[name]
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

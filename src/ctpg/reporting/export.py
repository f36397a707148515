"""The exported schedule written out (``ctpg export``): ``schedule.json``, ``schedule.py``, ``table.csv`` /
``table.json``, ``export.md`` and, with the optional ``onnx`` extra, ``schedule.onnx``, from a
:class:`ctpg.signoff.export.ScheduleExport`."""

from __future__ import annotations

import csv
import io
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ctpg.reporting.files import atomic_write_bytes, atomic_write_text, write_json
from ctpg.signoff.export import N_RANDOM, ScheduleExport, evaluator_source, formula, refine
from ctpg.signoff.exported_schedule import SCHEMA


def write_export(ex: ScheduleExport, out: str | Path, *, source: str = "", command: str = "", onnx: bool = True) -> list[Path]:
    """Write the files of the module docstring into ``out`` (``source``/``command`` are recorded in them;
    ``onnx``: try ``schedule.onnx``). Returns the paths written."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    inputs, gain_names, units, spec = ex.inputs, ex.gain_names, ex.units, ex.spec
    write_json(out / "schedule.json", {"schema": SCHEMA, "source": source, "inputs": [{"name": n, "unit": units[n]} for n in inputs],
                                       "gains": [{"name": n, "unit": units[n]} for n in gain_names], "formula": formula(spec),
                                       "policy": spec})
    atomic_write_bytes(out / "schedule.py", evaluator_source())  # ctpg.signoff.exported_schedule, unchanged: it reads schedule.json
    _write_tables(out, ex.T, ex.axes, inputs, gain_names, units, source)
    onnx_line = write_onnx(ex.policy, out / "schedule.onnx", ex.network, ex.probe) if onnx else "ONNX: not asked for."
    md = _export_md(source, command, inputs, gain_names, units, ex.axes, ex.lo, ex.hi, ex.err, ex.err_fine, ex.err_axis,
                    ex.mismatch, spec, onnx_line)
    atomic_write_text(out / "export.md", md)
    files = ["schedule.json", "schedule.py", "table.csv", "table.json", "export.md"]
    files += ["schedule.onnx"] if (out / "schedule.onnx").exists() else []
    return [out / f for f in files]


# --------------------------------------------------------------------------- ONNX
def write_onnx(policy: Any, path: Path, network: Any, probe: np.ndarray) -> str:
    """Write ``schedule.onnx`` (jax2onnx, float64, dynamic batch) and run it with onnxruntime at the ``probe``
    inputs against ``network`` (inputs -> gains); returns one sentence for ``export.md``: what was done, or why
    it was skipped (the extra not installed, or a conversion/runtime failure: reported, not raised)."""
    try:
        import onnxruntime as ort
        from jax2onnx import to_onnx
    except ImportError as exc:
        return f"ONNX: skipped (the optional extra is not installed: `pip install ctpg[onnx]`; {exc.name} is missing)."
    import jax

    try:
        model = to_onnx(jax.vmap(policy), [("N", probe.shape[1])], enable_double_precision=True)
        path.write_bytes(model.SerializeToString())
        sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        got = sess.run(None, {sess.get_inputs()[0].name: np.asarray(probe, np.float64)})[0]
    except Exception as exc:  # a converter or runtime limitation
        path.unlink(missing_ok=True)
        return f"ONNX: skipped, the conversion or its check failed ({type(exc).__name__}: {str(exc)[:200]})."
    err = float(np.max(np.abs(got - network(probe))))
    return (f"`schedule.onnx`: the network in ONNX (jax2onnx, float64, input `(N, {probe.shape[1]})`), run with onnxruntime "
            f"at the {len(probe)} check points: max abs difference to the policy {err:.1e}.")


def _write_tables(out: Path, T: np.ndarray, axes: Sequence[np.ndarray], inputs: Sequence[str], gain_names: Sequence[str],
                  units: Mapping[str, str], source: str) -> None:
    mesh = np.stack([m.ravel() for m in np.meshgrid(*axes, indexing="ij")], 1)
    flat = T.reshape(-1, T.shape[-1])
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow([f"{n} [{units[n]}]" for n in (*inputs, *gain_names)])
    for x, k in zip(mesh, flat):
        w.writerow([repr(float(v)) for v in (*x, *k)])
    atomic_write_text(out / "table.csv", buf.getvalue())
    write_json(out / "table.json", {
        "schema": SCHEMA, "source": source, "interpolation": "multilinear on the grid (first axis outermost)",
        "axes": [{"name": n, "unit": units[n], "values": a.tolist()} for n, a in zip(inputs, axes)],
        "gains": {g: {"unit": units[g], "values": T[..., j].tolist()} for j, g in enumerate(gain_names)},
    })


def _export_md(source: str, command: str, inputs: Sequence[str], gain_names: Sequence[str], units: Mapping[str, str],
               axes: Sequence[np.ndarray],
               lo: np.ndarray, hi: np.ndarray, err: Mapping[str, Any], err_fine: Mapping[str, Any],
               err_axis: Sequence[Mapping[str, Any]], mismatch: float,
               spec: Mapping[str, Any], onnx_line: str) -> str:
    g = lambda v: f"{v:.4g}"
    axis_lines = [f"| {n} | {units[n]} | {len(a)} | {g(a[0])} .. {g(a[-1])} | {g(lo_i)} .. {g(hi_i)} |"
                  for n, a, lo_i, hi_i in zip(inputs, axes, lo, hi)]

    def err_rows(e: Mapping[str, Any], label: str) -> list[str]:
        return [f"| {label} | {gn} | {e['max_abs'][j]:.3g} | {100 * e['max_rel_to_range'][j]:.2f}% |" for j, gn in enumerate(gain_names)]

    worst = ", ".join(f"{n} = {g(v)}" for n, v in zip(inputs, err["worst_point"]))
    ratio = max(err_fine["max_rel_to_range"]) / max(max(err["max_rel_to_range"]), 1e-300)
    trend = ("falls about as the square of the spacing, as for smooth gains" if ratio < 0.35 else
             "barely falls: somewhere the gains change faster than the table can follow (see the worst point), so refine "
             "that axis there rather than everywhere")
    per_axis = [f"| {n} only | " + " | ".join(f"{100 * e['max_rel_to_range'][j]:.2f}%" for j in range(len(gain_names))) + " |"
                for n, e in zip(inputs, err_axis)]
    return "\n".join([
        f"# Exported schedule of {source}", "", *([f"Made with `{command}`.", ""] if command else []),
        "## Files", "",
        "- `schedule.json`: the policy's layers (sizes, activations, weights, input scaling, output bounds) and its formula.",
        "- `schedule.py`: NumPy only, reads `schedule.json` beside it; `gains(inputs)` maps raw scheduling variables (N, "
        f"{len(inputs)}) in the order {', '.join(inputs)} to gains (N, {len(gain_names)}) {', '.join(gain_names)}. "
        f"Checked against the network at the table's grid and 256 random points: max abs difference {mismatch:.1e}.",
        "- `table.csv` (one row per grid point, first axis outermost) and `table.json` (axes and gain arrays).",
        f"- {onnx_line}", "",
        "## Formula", "", "```", *formula(spec), "```", "",
        "## Table axes (raw units)", "",
        "| input | unit | points | table range | visited by the training simulations |", "| --- | --- | --- | --- | --- |",
        *axis_lines, "",
        "## Multilinear interpolation of the table against the network", "",
        f"Largest error over the cell midpoints and {N_RANDOM} random points of the visited box (clipped to the table), "
        "absolute and relative to the gain's range over the table; the twice-as-fine table inserts every midpoint "
        f"({' x '.join(str(len(a)) for a in refine(axes))} points).", "",
        "| table | gain | max abs error | relative to range |", "| --- | --- | --- | --- |",
        *err_rows(err, "this table"), *err_rows(err_fine, "twice as fine"), "",
        f"Worst point of this table: {worst} ({gain_names[err['worst_gain']]}). Halving every spacing, the error {trend}.", "",
        "Error relative to range when only one axis is made twice as fine (which axis the table needs finer):", "",
        "| axis refined | " + " | ".join(gain_names) + " |", "| --- |" + " --- |" * len(gain_names), *per_axis, "",
        "Give the axes with `--grid FILE` (a JSON or TOML mapping of input name to increasing values, raw units).", ""])

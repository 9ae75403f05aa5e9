"""`ugotme check BUNDLE`: how a bundle's graphs load on this CPU, and why.

Prints this CPU (model, ISA flags, cores, the int8 kernel onnxruntime picks), the CPU the bundle's
gates ran on, each graph's precision as it will load with the reason and its self-check figures
(here and at export), and a one-line verdict. Exit 0 when every graph loads as exported, 1 when an
int8 graph falls back to fp32 here, 2 when the bundle does not open.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional, TextIO

from ugotme.runtime.bundle.loader import Bundle, BundleOptions, LoadReason, open_bundle
from ugotme.runtime.bundle.cpu import CpuInfo, Int8Kernel, this_cpu
from ugotme.runtime.errors import ManifestError
from ugotme.runtime.bundle.manifest import GRAPH_ROLES, Manifest

log = logging.getLogger(__name__)

EXIT_OK, EXIT_FALLBACK, EXIT_BAD_BUNDLE = 0, 1, 2

_REASONS = {
    LoadReason.FP32_ONLY: "no int8 variant in the bundle",
    LoadReason.FP32_ASKED: "fp32 asked for",
    LoadReason.INT8_CHECKED: "int8 self-check passed on this CPU",
    LoadReason.INT8_UNCHECKED: "int8 without a self-check sample (older bundle): unmeasured on this CPU",
    LoadReason.INT8_CHECK_OFF: "int8, self-check skipped",
    LoadReason.INT8_FELL_BACK: "int8 FAILED its self-check on this CPU: fp32 loaded instead",
}


@dataclass(frozen=True)
class CheckOptions:
    bundle: Path
    precision: str = "auto"
    json: bool = False


def report(bundle: Bundle, cpu: CpuInfo) -> dict[str, Any]:
    """The check as data (what ``--json`` prints)."""
    m: Manifest = bundle.manifest
    graphs = {}
    for role in GRAPH_ROLES:
        load = bundle.loads.get(role)
        if load is None:
            continue
        int8 = m.graphs[role].files.get("int8")
        exported = {g.metric: g.value for g in (int8.self_check.gates if int8 and int8.self_check else [])}
        graphs[role] = {
            "precision": load.precision, "reason": load.reason.value, "int8_status": m.graphs[role].int8_status,
            "self_check": None if load.check is None else {
                "ms": round(load.check.ms, 2), "passed": load.check.passed,
                "gates": [{"metric": g.metric, "value": g.value, "threshold": g.threshold,
                           "higher_is_better": g.higher_is_better, "passed": g.passed,
                           "export_value": exported.get(g.metric)} for g in load.check.gates]}}
    return {"cpu": dataclasses.asdict(cpu.record()), "export_cpu": dataclasses.asdict(m.export_cpu)
            if m.export_cpu else None, "bundle": bundle.version, "graphs": graphs,
            "int8_fallbacks": bundle.int8_fallbacks}


def render(data: dict[str, Any], out: TextIO) -> None:
    """The human-readable table of ``report``'s data."""
    cpu = data["cpu"]
    out.write(f"this CPU:   {cpu['model']}, {cpu['cores']} cores usable\n")
    out.write(f"            int8 kernel: {Int8Kernel(cpu['int8_kernel']).label}\n")
    out.write(f"            ISA flags: {' '.join(cpu['flags']) or 'unknown'}\n")
    exp = data["export_cpu"]
    where = (f"{exp['model']} (int8 kernel {exp['int8_kernel']})" if exp else "not recorded (older bundle)")
    out.write(f"bundle:     {data['bundle']}, gates measured on {where}\n\n")
    out.write(f"{'graph':<13} {'loads as':<9} {'why':<64} self-check here (export)\n")
    for role, g in data["graphs"].items():
        check = g["self_check"]
        figures = "-" if check is None else f"{check['ms']:.1f} ms: " + "; ".join(
            f"{x['metric']} {x['value']:.4g} {'>=' if x['higher_is_better'] else '<='} {x['threshold']:.4g}"
            + ("" if x["export_value"] is None else f" ({x['export_value']:.4g})")
            + ("" if x["passed"] else " FAIL") for x in check["gates"])
        why = _REASONS[LoadReason(g["reason"])]
        if g["reason"] == LoadReason.FP32_ONLY.value and g["int8_status"] != "not built":
            why = "int8 rejected at export (manifest: int8_status)"
        out.write(f"{role:<13} {g['precision']:<9} {why:<64} {figures}\n")
    out.write("\n" + verdict(data) + "\n")


def verdict(data: dict[str, Any]) -> str:
    fallbacks = data["int8_fallbacks"]
    precisions = [g["precision"] for g in data["graphs"].values()]
    if fallbacks:
        return (f"FALLBACK: {len(fallbacks)} int8 graph(s) fail their self-check on this CPU and run fp32: "
                f"{', '.join(fallbacks)}")
    unchecked = [r for r, g in data["graphs"].items() if g["reason"] == LoadReason.INT8_UNCHECKED.value]
    tail = f"; int8 unmeasured on this CPU (no self-check sample): {', '.join(unchecked)}" if unchecked else ""
    return (f"OK: every graph loads as exported ({precisions.count('int8')} int8, "
            f"{precisions.count('fp32')} fp32){tail}")


def run(options: CheckOptions, out: Optional[TextIO] = None, err: Optional[TextIO] = None) -> int:
    out, err = out or sys.stdout, err or sys.stderr
    cpu = this_cpu()
    try:
        bundle = open_bundle(options.bundle, BundleOptions(precision=options.precision))
    except ManifestError as exc:
        err.write(f"ugotme check: {exc}\n")
        return EXIT_BAD_BUNDLE
    data = report(bundle, cpu)
    if options.json:
        out.write(json.dumps(data, indent=2) + "\n")
    else:
        render(data, out)
    return EXIT_FALLBACK if data["int8_fallbacks"] else EXIT_OK


def _run_args(args: argparse.Namespace) -> int:
    return run(CheckOptions(bundle=Path(args.bundle), precision=args.precision, json=args.json))


def register(sub: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    """Add the `check` subcommand."""
    p = sub.add_parser("check", help="how a bundle's graphs load on this CPU (int8 self-checks); exit 1 on "
                                     "an int8 fallback", description=__doc__.split("\n\n")[0],
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("bundle", metavar="BUNDLE", help="bundle folder")
    p.add_argument("--precision", choices=("auto", "fp32", "int8"), default="auto",
                   help="as serve would load it: auto takes int8 where kept and passing its self-check here")
    p.add_argument("--json", action="store_true", help="print the report as JSON instead of a table")
    p.set_defaults(func=_run_args)

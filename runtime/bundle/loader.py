"""Open a bundle folder: read its manifest, check hashes, open one session per graph and check
each graph's inputs and outputs against the manifest. A mismatch is a ManifestError naming it.

An int8 graph is used only if its self-check sample (``runtime/bundle/self_check.py``) passes on this CPU;
otherwise its fp32 graph is loaded instead, and the Bundle's ``loads`` say so and why."""

from __future__ import annotations

import enum
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Sequence

import onnxruntime as ort

from ugotme.runtime.errors import ManifestError
from ugotme.runtime.bundle.cpu import this_cpu
from ugotme.runtime.bundle.manifest import (GRAPH_ROLES, GraphFile, GraphSpec, Manifest, TensorSpec, sha256_file,
                                            verify_hashes)
from ugotme.runtime.bundle.self_check import SelfCheckResult, run_self_check
from ugotme.runtime.bundle.sessions import SessionOptions, make_session

log = logging.getLogger(__name__)

_ORT_TYPES = {"tensor(float)": "float32", "tensor(int64)": "int64"}


@dataclass(frozen=True)
class BundleOptions:
    """Which precision to run and the thread settings of each graph's session.

    ``precision``: "auto" takes int8 where the bundle kept an int8 variant (it passed its gate) and
    it passes its self-check on this CPU, else fp32; "fp32" forces fp32; "int8" requires int8 for
    every graph that has one and fails otherwise (a failed self-check included).
    ``self_check``: run int8 graphs' self-check samples at load (off: trust the export gates).
    """

    precision: str = "auto"
    self_check: bool = True
    sessions: dict[str, SessionOptions] = field(default_factory=dict)  # role -> options
    default_session: SessionOptions = SessionOptions()
    verify_hashes: bool = True

    def session_for(self, role: str) -> SessionOptions:
        return self.sessions.get(role, self.default_session)


class LoadReason(enum.Enum):
    """Why a graph was loaded at the precision it was (the value is the code in JSON)."""

    FP32_ONLY = "fp32_only"  # the bundle has no int8 variant of it
    FP32_ASKED = "fp32_asked"  # precision "fp32" was asked for
    INT8_CHECKED = "int8_self_check_passed"
    INT8_UNCHECKED = "int8_no_self_check"  # the bundle predates self-checks: unmeasured on this CPU
    INT8_CHECK_OFF = "int8_self_check_off"  # BundleOptions.self_check was off
    INT8_FELL_BACK = "int8_failed_self_check"  # fp32 loaded instead


@dataclass(frozen=True)
class GraphLoad:
    """How one graph role was loaded: the precision used, why, and its self-check on this CPU."""

    role: str
    precision: str
    reason: LoadReason
    check: Optional[SelfCheckResult] = None


@dataclass
class Bundle:
    path: Path
    manifest: Manifest
    sessions: dict[str, ort.InferenceSession]
    chosen: dict[str, GraphFile]  # role -> file actually loaded
    loads: dict[str, GraphLoad] = field(default_factory=dict)  # role -> how it was loaded

    @property
    def version(self) -> str:
        return f"{self.manifest.bundle_name}@{self.manifest.bundle_version}"

    @property
    def int8_fallbacks(self) -> list[str]:
        """The roles whose int8 graph failed its self-check here (fp32 runs instead)."""
        return [r for r, load in self.loads.items() if load.reason is LoadReason.INT8_FELL_BACK]


def choose_file(role: str, spec: GraphSpec, precision: str) -> GraphFile:
    if precision == "fp32":
        return spec.files["fp32"]
    if precision == "int8":
        if "int8" not in spec.files:
            raise ManifestError(f"graph {role}: no int8 variant ({spec.int8_status})")
        return spec.files["int8"]
    if precision == "auto":
        return spec.files.get("int8", spec.files["fp32"])
    raise ManifestError(f"precision {precision!r} not in ('auto', 'fp32', 'int8')")


def check_graph(role: str, spec: GraphSpec, session: ort.InferenceSession) -> None:
    """Compare the session's inputs/outputs with the manifest's declaration."""
    diffs: list[str] = []
    for kind, declared, actual in (("input", spec.inputs, session.get_inputs()),
                                   ("output", spec.outputs, session.get_outputs())):
        if [t.name for t in declared] != [a.name for a in actual]:
            diffs.append(f"{kind} names {[a.name for a in actual]} != manifest {[t.name for t in declared]}")
            continue
        for t, a in zip(declared, actual):
            dtype = _ORT_TYPES.get(a.type, a.type)
            if dtype != t.dtype:
                diffs.append(f"{kind} {t.name}: dtype {dtype} != manifest {t.dtype}")
            if len(a.shape) != len(t.shape):
                diffs.append(f"{kind} {t.name}: rank {len(a.shape)} != manifest {len(t.shape)}")
                continue
            for i, (dim, want) in enumerate(zip(a.shape, t.shape)):
                if isinstance(want, int) and dim != want:
                    diffs.append(f"{kind} {t.name}: axis {i} is {dim}, manifest says {want}")
                if isinstance(want, str) and isinstance(dim, int):
                    diffs.append(f"{kind} {t.name}: axis {i} is fixed {dim}, manifest says dynamic {want!r}")
    if diffs:
        raise ManifestError(f"graph {role} does not match the manifest: " + "; ".join(diffs))


def _check_roles(roles: Sequence[str]) -> None:
    unknown = [r for r in roles if r not in GRAPH_ROLES]
    if unknown:
        raise ManifestError(f"unknown graph roles {unknown}; known: {GRAPH_ROLES}")


def _check_files(path: Path, role: str, gf: GraphFile, options: BundleOptions) -> None:
    for rel, digest in gf.paths().items():
        if not (path / rel).is_file():
            raise ManifestError(f"graph {role}: {rel} missing from bundle {path}")
        if options.verify_hashes and sha256_file(path / rel) != digest:
            raise ManifestError(f"graph {role}: {rel} sha256 differs from the manifest")


def _session(path: Path, role: str, spec: GraphSpec, gf: GraphFile, options: BundleOptions) -> ort.InferenceSession:
    try:
        sess = make_session(path / gf.file, options.session_for(role))
    except Exception as exc:  # onnxruntime raises its own exception types
        raise ManifestError(f"graph {role}: {gf.file} could not be loaded: {exc}") from exc
    check_graph(role, spec, sess)
    return sess


def _load_role(path: Path, role: str, spec: GraphSpec, options: BundleOptions,
               check_file: bool) -> tuple[ort.InferenceSession, GraphFile, GraphLoad]:
    """One checked session for ``role``; an int8 graph that fails its self-check is swapped for fp32."""
    gf = choose_file(role, spec, options.precision)
    if check_file:
        _check_files(path, role, gf, options)
    sess = _session(path, role, spec, gf, options)
    if gf.precision != "int8":
        reason = LoadReason.FP32_ASKED if options.precision == "fp32" else LoadReason.FP32_ONLY
        return sess, gf, GraphLoad(role, gf.precision, reason)
    if gf.self_check is None or not options.self_check:
        if gf.self_check is None:
            log.warning("graph %s: int8 file %s has no self-check sample (exported before self-checks): "
                        "its accuracy on this CPU is unmeasured", role, gf.file)
        reason = LoadReason.INT8_UNCHECKED if gf.self_check is None else LoadReason.INT8_CHECK_OFF
        return sess, gf, GraphLoad(role, "int8", reason)
    result = run_self_check(role, path, gf.file, gf.self_check, sess)
    if result.passed:
        log.info("graph %s: int8 self-check passed in %.1f ms: %s", role, result.ms, result.figures())
        return sess, gf, GraphLoad(role, "int8", LoadReason.INT8_CHECKED, result)
    cpu = this_cpu().describe()
    if options.precision == "int8":
        raise ManifestError(f"graph {role}: int8 file {gf.file} fails its self-check on this CPU ({cpu}): "
                            f"{result.figures()}; precision 'int8' was required")
    log.warning("graph %s: int8 file %s fails its self-check on this CPU (%s): %s; the fp32 graph is loaded "
                "instead", role, gf.file, cpu, result.figures())
    fp32 = spec.files["fp32"]
    if check_file:
        _check_files(path, role, fp32, options)
    del sess
    return _session(path, role, spec, fp32, options), fp32, GraphLoad(role, "fp32", LoadReason.INT8_FELL_BACK, result)


def _open_sessions(path: Path, manifest: Manifest, roles: Sequence[str], options: BundleOptions,
                   check_file: bool) -> Bundle:
    """One checked session per role (``check_file``: the chosen file's presence and sha256 first)."""
    bundle = Bundle(path, manifest, {}, {})
    for role in roles:
        spec = manifest.graphs[role]
        sess, gf, load = _load_role(path, role, spec, options, check_file)
        bundle.sessions[role], bundle.chosen[role], bundle.loads[role] = sess, gf, load
        log.info("loaded %s: %s (%s)%s", role, gf.file, gf.precision, "" if spec.trained else " [UNTRAINED]")
    return bundle


def open_bundle(path: Path, options: Optional[BundleOptions] = None,
                skip_roles: Sequence[str] = ()) -> Bundle:
    """Open a bundle folder: the manifest validated, every file's sha256 checked (the whole
    bundle, whatever is loaded), one checked session per graph role except ``skip_roles`` (e.g.
    an engine that will not use its face encoder does not load it)."""
    options = options or BundleOptions()
    path = Path(path)
    manifest = Manifest.load(path)
    _check_roles(skip_roles)
    if options.verify_hashes:
        verify_hashes(manifest, path)
    for role in skip_roles:
        log.info("not loaded: %s (not used)", role)
    bundle = _open_sessions(path, manifest, [r for r in GRAPH_ROLES if r not in skip_roles], options,
                            check_file=False)
    if manifest.untrained_components:
        log.warning("bundle %s has untrained components: %s", path, ", ".join(manifest.untrained_components))
    return bundle


def open_graphs(path: Path, roles: Sequence[str], options: Optional[BundleOptions] = None) -> Bundle:
    """Open only some graphs of a bundle (e.g. the three MTCNN roles for ``ugotme detect``).

    Same checks as open_bundle, restricted to ``roles``: the manifest is read and validated, the
    sha256 of each chosen graph file is checked (other files are not read), and each session is
    checked against the manifest. The returned Bundle's ``sessions``/``chosen`` hold only ``roles``.
    """
    options = options or BundleOptions()
    path = Path(path)
    manifest = Manifest.load(path)
    _check_roles(roles)
    return _open_sessions(path, manifest, roles, options, check_file=True)


def spec_names(specs: list[TensorSpec]) -> list[str]:
    return [t.name for t in specs]

"""Does every pad position of a row get one text-encoder state? Measured at export, per kept precision.

The runtime's shortcut (``runtime.text.encoder``: a padded row runs as its real tokens plus one pad)
is declared in ``TextConfig.pad_states`` only when it reproduces the padded run on real prompts here.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from ugotme.runtime.bundle.manifest import PAD_STATES_POSITIONAL, PAD_STATES_SHARED, GateRecord, GraphSpec, TextConfig
from ugotme.runtime.bundle.sessions import SessionOptions, make_session
from ugotme.runtime.text.prompt import pad_batch
from ugotme.runtime.text.encoder import TextEncoder

from ugotme.export.graphs.onnx_io import ExportError, relative_max_abs_gate

log = logging.getLogger(__name__)

# max |short run - padded run| over every position, relative to max |padded|: the two runs are the
# same arithmetic where pads are shared, so anything above rounding means they are positional.
PAD_STATES_TOLERANCE = 1e-5
PAD_STATE_ROWS = 6  # real prompts, each cut to half the padded length so that it has many pads


@dataclass
class PadStatesOutcome:
    """The mode for ``TextConfig.pad_states``, the gate of each precision (recorded when shared),
    and a note in words for the text encoder's ``GraphSpec.notes``."""

    mode: str
    gates: dict[str, GateRecord] = field(default_factory=dict)
    note: str = ""


def measure_pad_states(spec: GraphSpec, bundle_dir: Path, text_cfg: TextConfig, rows: Sequence[np.ndarray],
                       pad_to: int, threads: int = 2) -> PadStatesOutcome:
    """Run ``rows`` padded to ``pad_to`` in full and the short way, with every file of ``spec``."""
    rows = [np.asarray(r, np.int64)[-(pad_to // 2):] for r in rows[:PAD_STATE_ROWS]]
    if not rows or pad_to < 4:
        raise ExportError(f"pad-state check needs real prompts and pad_to >= 4 (got {len(rows)}, {pad_to})")
    ids, mask = pad_batch(rows, pad_to, text_cfg.pad_id)
    full_cfg = dataclasses.replace(text_cfg, pad_states=PAD_STATES_POSITIONAL)
    short_cfg = dataclasses.replace(text_cfg, pad_states=PAD_STATES_SHARED)
    what = f"{len(rows)} real prompts cut to <= {pad_to // 2} tokens, padded to {pad_to}"
    gates: dict[str, GateRecord] = {}
    for precision, record in spec.files.items():
        session = make_session(Path(bundle_dir) / record.file, SessionOptions(intra_op_threads=threads))
        padded = TextEncoder(session, spec, full_cfg).encode(ids, mask)
        short = TextEncoder(session, spec, short_cfg).encode(ids, mask)
        scale = float(np.abs(padded).max()) or 1.0
        gate = relative_max_abs_gate(f"hidden_states {precision}, real tokens + one pad vs padded, all "
                                     "positions / max|padded|", short, padded, scale, PAD_STATES_TOLERANCE,
                                     inputs=f"{what}; max|padded| {scale:.3g}")
        gates[precision] = gate
        log.info("text_encoder %s pad states: short vs padded %.3g of max|states| (threshold %.3g)",
                 precision, gate.value, gate.threshold)
    if all(g.passed for g in gates.values()):
        return PadStatesOutcome(PAD_STATES_SHARED, gates,
                                "pad states shared: exact padding runs the real tokens plus one pad")
    worst = max(gates.values(), key=lambda g: g.value)
    return PadStatesOutcome(PAD_STATES_POSITIONAL, {},
                            f"pad states positional ({worst.name}: {worst.value:.3g}): exact padding runs "
                            "every position")

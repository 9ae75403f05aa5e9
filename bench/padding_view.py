"""An exact-padding view of a dynamic-padding bundle, to time the reference-exact mode.

The view is a folder of symbolic links to the bundle's graph and tokenizer files plus a copy of
its manifest with ``fusion.padding = "exact"``: the engine then pads every turn's text to
``text_tokens`` (256) and its faces to ``max_frames`` (100) slots, as the reference model needs
for its logits, while running the same graphs. For a masked-variant bundle the logits do not
change (the masks make padding irrelevant); the cost is that of the reference-exact mode (the
reference variant's fusion graph differs only by the mask operations). A real reference bundle
(``ugotme export --paper-size --int8``) can be benchmarked directly instead; this view saves a
second multi-gigabyte export on a small machine.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

from ugotme.runtime.bundle.manifest import MANIFEST_NAME, Manifest

log = logging.getLogger(__name__)

__all__ = ["exact_padding_view"]


def exact_padding_view(bundle_dir: Path, out_dir: Path) -> Path:
    """Write the view into ``out_dir`` (created; must not hold a manifest yet). Returns it."""
    bundle_dir, out_dir = Path(bundle_dir).resolve(), Path(out_dir)
    manifest = Manifest.load(bundle_dir)
    if manifest.fusion.padding == "exact":
        raise ValueError(f"{bundle_dir} already uses exact padding")
    out_dir.mkdir(parents=True, exist_ok=True)
    if (out_dir / MANIFEST_NAME).exists():
        raise FileExistsError(f"{out_dir} already holds a bundle")
    for rel in manifest.all_files():
        target = out_dir / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        os.symlink(bundle_dir / rel, target)
    data = json.loads((bundle_dir / MANIFEST_NAME).read_text(encoding="utf-8"))
    data["fusion"]["padding"] = "exact"
    data["description"] = (data.get("description", "") + " [benchmark view: fusion.padding forced to "
                           "'exact' over the same graph files]").strip()
    (out_dir / MANIFEST_NAME).write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")
    Manifest.load(out_dir)  # the view must still be a valid manifest
    log.info("exact-padding view of %s in %s", bundle_dir, out_dir)
    return out_dir

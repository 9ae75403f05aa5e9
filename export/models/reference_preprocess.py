"""What the paper's training code fed its model, as manifest data for reference-format exports.

Read from lipzh5/VisionLanguageEmotion (``datasets.py``, ``conf/config.yaml``):
- text: ``load_meld_turn`` replaces the curly apostrophe with ``'`` and deletes ``"`` in every
  utterance before the prompt is built;
- faces: ``preprocess_input_vision_encoder`` reads each face crop with ``cv2.imread`` (BGR) and hands
  the array on as if it were RGB; ``Resize`` takes it to 160 x 160 with INTER_AREA when shrinking and
  INTER_CUBIC otherwise; ``ToTensor`` + ``Normalize(0.5, 0.5)`` is ``(x - 127.5) / 127.5``; with
  ``train.vfeat_neutral_norm`` on, the neutral crop is subtracted as uint8 arrays (wrapping modulo 256)
  before scaling. The runtime applies these through ``FacePreprocess`` and ``TextConfig``.
"""

from __future__ import annotations

from ugotme.runtime.bundle.manifest import FacePreprocess

REFERENCE_TEXT_REPLACEMENTS: list[tuple[str, str]] = [("\u2019", "'"), ('"', "")]
# the key of the reference config (its pickled ``opt``) that switches neutral normalisation on
NEUTRAL_NORM_OPTION = ("train", "vfeat_neutral_norm")


def reference_face_preprocess(*, neutral_norm: bool, max_frames: int) -> FacePreprocess:
    """The face inputs of the paper's training code (module docstring) for ``max_frames`` slots."""
    return FacePreprocess(
        crop_size=160, margin=0, interpolation="area_down_cubic_up", channel_order="BGR",
        pixel_offset=127.5, pixel_scale=1.0 / 127.5,
        neutral_normalisation="uint8_wrap_delta_first_face" if neutral_norm else "none",
        max_frames=max_frames)

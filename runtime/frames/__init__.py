"""Frames in: the bounded ring of raw frames, their decoding and the per-slot store of what vision found."""

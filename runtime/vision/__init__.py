"""Vision: MTCNN detection, the speaker track, face crops and encoding, face speculation and a turn's faces."""

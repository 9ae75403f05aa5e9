"""The wire formats both ends speak: the native protocol (docs/PROTOCOL.md), the HumanoidVLE-compatible
requests and replies, and CURVE transport security. Imports nothing of the runtime or the server."""

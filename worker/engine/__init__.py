"""The caustic design engine: a pure library (no HTTP, no Redis)."""

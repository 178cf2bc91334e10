"""The Viser dashboard: a Zenoh subscriber that shows any graphmpc service (docs/dashboard.md)."""

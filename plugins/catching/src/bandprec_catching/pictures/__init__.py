"""Pictures of plans: 3-D replays (meshcat) and figures (matplotlib)."""

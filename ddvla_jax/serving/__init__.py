"""Policy serving over the openpi websocket protocol (`python -m ddvla_jax.serve`; docs/serving.md)."""

"""The compiled kernels (``csrc/``, built by setup.py), their Python bindings and fallbacks, and the allocator setting."""

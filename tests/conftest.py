"""Hypothesis profiles for the fault-injection suites (tests/test_fuzz_*.py), chosen by ``HYPOTHESIS_PROFILE``.

* ``ci`` (the default, ``make test``): a few examples per suite, so that the suites stay a part of
  every run of the tests;
* ``fuzz`` (``make fuzz``): ten times as many, a few minutes in all.

Each fault suite scales its examples from ``settings.default.max_examples`` (tests/_fuzz.py). Every
other hypothesis test in this directory sets its own ``max_examples`` and ``deadline``, so that the
profile leaves them as they are.
"""

from __future__ import annotations

import os

from hypothesis import settings

settings.register_profile("ci", max_examples=4, stateful_step_count=4, deadline=None, print_blob=True)
settings.register_profile("fuzz", max_examples=40, stateful_step_count=6, deadline=None, print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

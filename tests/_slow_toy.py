"""The toy task with a pause after every step (``SLOW_TOY_SLEEP`` seconds, default none), for tests that need a
run still training in another process (the sweep's workers, which the fault hooks of tests/_toy_cli.py do not
reach: a spawned process does not run their ``__main__`` block)."""

from __future__ import annotations

import os
import time

from _toy import Toy, ToySchedule


class SlowSchedule(ToySchedule):
    def update(self, step, terms):
        super().update(step, terms)
        time.sleep(float(os.environ.get("SLOW_TOY_SLEEP", "0")))


class SlowToy(Toy):
    """:class:`Toy`, pausing after every step."""

    def schedule(self):
        self.last_schedule = SlowSchedule()
        return self.last_schedule

"""Test-suite settings: property tests draw the same examples on every run (a CI result
must not depend on the day); ``HYPOTHESIS_PROFILE=explore`` draws fresh ones."""

from __future__ import annotations

import os

from hypothesis import settings

settings.register_profile("deterministic", derandomize=True, database=None)
settings.register_profile("explore", derandomize=False)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "deterministic"))

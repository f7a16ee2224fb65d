"""Test-suite settings shared by every package's tests."""

from __future__ import annotations

import os

from hypothesis import settings

# Property tests draw their examples from a fixed seed, so a run on CI explores exactly
# what a developer's run did; `pytest --hypothesis-seed=N` or HYPOTHESIS_PROFILE=explore
# widens the search on purpose.
settings.register_profile("deterministic", derandomize=True, deadline=None)
settings.register_profile("explore", deadline=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "deterministic"))

"""Suite-wide settings. Hypothesis's per-example deadline is a timing check: on these shared
machines a host stall makes one example slow (a 284 ms example failed the 200 ms default once),
so it is off; timings belong in benchmarks/, never in pass/fail tests."""

from hypothesis import settings

settings.register_profile("reachsteer", deadline=None)
settings.load_profile("reachsteer")

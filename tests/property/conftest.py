"""Property-based tests (hypothesis) of the pure functions. Kept fast: a modest number of
examples per property and no deadline (a shared 2-core machine has slow moments)."""

from hypothesis import HealthCheck, settings

settings.register_profile(
    "studio",
    max_examples=40,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
    derandomize=True,
    database=None,  # derandomized: nothing to replay, and no .hypothesis folder in the tree
)
settings.load_profile("studio")

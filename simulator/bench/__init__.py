"""The benchmark: ``magician-bench`` (:mod:`.cli`), its suites, runs, daemon connection and report."""

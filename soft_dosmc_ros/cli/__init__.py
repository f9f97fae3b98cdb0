"""Command-line tools: ``soft-dosmc`` and friends (``command(...) -> int`` plus ``main()``)."""

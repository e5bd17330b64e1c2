"""Command-line tools: one module per tool holding its ``main(argv=None) -> int``."""

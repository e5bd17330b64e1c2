"""The command-line tools: one module per tool, each with ``main(argv=None) -> int``."""

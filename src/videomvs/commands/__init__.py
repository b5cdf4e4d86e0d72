"""Sub-commands of the ``videomvs`` CLI: one module each, a dataclass config and ``run(config) -> int``."""

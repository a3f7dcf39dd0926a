"""One module per pipeline stage: a frozen config dataclass and ``run(config, store) -> StageResult``."""

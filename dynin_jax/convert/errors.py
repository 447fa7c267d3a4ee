"""The one error type of the converters."""


class ConversionError(ValueError):
    """A checkpoint cannot be converted: missing, unexpected or mis-shaped tensors, an incompatible
    config, or a damaged file. The message lists every problem found, not only the first."""

    def __init__(self, what: str, problems: list[str] | str):
        problems = [problems] if isinstance(problems, str) else list(problems)
        self.problems = problems
        body = "\n".join(f"  - {p}" for p in problems)
        super().__init__(f"{what}:\n{body}" if len(problems) != 1 else f"{what}: {problems[0]}")

"""Command-line argument types shared by the experiment scripts."""


def seed_list(text: str) -> list[int]:
    """Noise seeds from ``"3-9"`` (an inclusive range) or ``"0,1,2"``."""
    if "-" in text:
        a, b = text.split("-")
        return list(range(int(a), int(b) + 1))
    return [int(x) for x in text.split(",")]

"""Entry point placeholder; replaced by the simulator CLI."""


def main() -> None:  # pragma: no cover
    raise SystemExit("sitl CLI not built yet")

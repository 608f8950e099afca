"""multipolar: transfer RL from a zoo of frozen source policies (MULTIPOLAR, IJCAI 2020)."""

__version__ = "0.3.0.dev0"

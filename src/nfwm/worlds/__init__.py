"""The worlds of the paper, each a parameter dataclass plus pure batched functions."""

"""Errors that several modules raise, in a module that imports nothing heavy (``occmae info`` never loads torch)."""


class CheckpointError(ValueError):
    """A checkpoint that cannot be used as asked; the message names the file and what differs."""

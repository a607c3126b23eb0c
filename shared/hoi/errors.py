"""The error of bad input, in a module of its own so that the readers of the contract's parts (contract.py, body.py)
can share it without importing each other. `hoi.contract.InputError` is this class."""


class InputError(ValueError):
    """Bad input: the message names the file or field and the problem."""

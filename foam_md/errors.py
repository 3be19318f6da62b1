"""Errors raised for bad input; the CLI prints their message as one line."""


class FoamInputError(ValueError):
  """Input that foam_md cannot use: the message names the key, bubble or file."""

"""Statistics as small pure functions on counts and arrays; results are frozen dataclasses.
Nothing here reads files or prints."""

"""Error types shared by every layer.

``InputError`` is the one the command line turns into a one-line message and exit
status 2: the user gave something wrong (a flag, a ref, a file). Anything else is a bug or
an environment failure and exits with status 1.
"""


class InputError(ValueError):
    """Bad user input: an option out of range, an unknown ref, an unreadable file.

    Its message is one line whatever it quotes (a key with a newline in a hand-edited file):
    runs of whitespace become one space.
    """

    def __init__(self, message: object = "") -> None:
        super().__init__(" ".join(str(message).split()))

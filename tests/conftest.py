"""Suite-wide setup."""

import signal

from hypothesis import settings


def pytest_configure(config):
    # A shell that starts the tests in the background (`scripts/test &`, or a CI runner that
    # does) leaves SIGINT ignored, and an ignored signal stays ignored in every process started
    # from here: the Ctrl-C tests would then meet programs that cannot be interrupted. A
    # handler, unlike "ignore", is reset to the default in a child, as a terminal's shell does.
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


# `pytest --hypothesis-profile=stress tests/test_polhemus.py`: twenty times the examples, to
# look for rare inputs a parser mishandles before CI's random draw does
settings.register_profile("stress", max_examples=2000, deadline=None)

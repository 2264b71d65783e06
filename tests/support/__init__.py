"""What tests share: builders, scripted answerers and people, and the server harness.

Test modules import from here only (never from each other, never from ``conftest``); fixtures stay
in the ``conftest.py`` files.
"""

TEST_ENV = "Hopper-v5"
"""The environment most oracle tests run on (cheap, and it terminates, which tests edge cases)."""

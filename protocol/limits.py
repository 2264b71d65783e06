"""Size limits every encoder and decoder enforces, so no message can exhaust an answerer."""

from __future__ import annotations

MAX_MESSAGE_BYTES = 16 * 1024 * 1024
"""Largest encoded message accepted, in bytes."""
MAX_ITEMS = 256
"""Most items (segments, pairs or start states) in one query."""
MAX_SEGMENT_STEPS = 1000
"""Most steps in one segment, demonstration or correction."""
MAX_ARRAY_ELEMENTS = 4_000_000
"""Most elements in one array."""
MAX_ARRAY_DIMS = 4
"""Most dimensions of one array."""
MAX_STRING_LENGTH = 256
"""Longest id or name (query id, env id, answerer id)."""
MAX_STATUS_DETAILS = 256
"""Most entries in a status message's ``details`` map."""

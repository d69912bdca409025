"""Text encoders (TextEncoder interface). None is built in yet: see the semantics issue."""

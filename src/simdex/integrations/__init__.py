"""Bridges to other libraries' training code (imported only when used)."""

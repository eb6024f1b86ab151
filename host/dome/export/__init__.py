"""Exports of a session, stack or fit for the RTI world's own tools (docs/exports.md): `dome export`."""

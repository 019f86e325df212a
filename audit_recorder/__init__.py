"""audit_recorder."""

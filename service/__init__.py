"""HTTP service (filled by the service issue)."""

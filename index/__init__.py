"""Gallery ingestion and the FAISS + SQLite store (filled by the index issue)."""

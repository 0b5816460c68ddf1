"""lscem's benchmark suite (installed as ``lscem.bench``; ``lscem bench`` runs it)."""

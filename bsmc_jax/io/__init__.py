"""Files: atomic writes, JSON reading, the gains file."""

"""Response metrics: of a stored trajectory, and streamed inside the scan."""

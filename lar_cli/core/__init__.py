"""What every layer shares: errors, provenance and atomic writes, run directories, progress bars
and worker processes. Imports nothing of lar but the version."""

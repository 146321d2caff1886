"""larpose: camera re-localization by absolute pose regression refined with PAE-based RPR.

This package is the torch-free core every layer may import: pose math, errors,
atomic file writes, dataset readers, the offline renderer, the bundle manifest and the CLI.
"""

__version__ = "0.1.0"

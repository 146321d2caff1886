"""Names the torch-free CLIs offer and the torch-side modules define (the CLIs cannot import those).

``PROFILE_NAMES`` are the keys of ``training.profiles.PROFILES`` (a test pins them); ``SELECTIONS``
are the report sections of ``larpose reproduce --only`` (``training.reproduce`` reads them here).
"""

PROFILE_NAMES = ("smoke", "cpu", "paper")
SELECTIONS = ("table1", "table2", "table3", "table4", "figure", "ablations", "runtime")

"""Names the torch-free CLIs offer and the torch-side modules define (the CLIs cannot import those).

``PROFILE_NAMES`` are the keys of ``training.profiles.PROFILES`` (a test pins them); ``SELECTIONS``
are the report sections of ``larpose reproduce --only`` (``training.reproduce`` reads them here);
``TRANSLATION_GAIN_HELP`` describes ``models.pae_rpr.PAERPR.translation_gain`` for ``larpose eval``
and ``larpose export``.
"""

PROFILE_NAMES = ("smoke", "cpu", "paper")
SELECTIONS = ("table1", "table2", "table3", "table4", "figure", "ablations", "runtime")
TRANSLATION_GAIN_HELP = ("fraction of the regressed relative translation each refinement step applies (0: the "
                         "position stays where the refinement started; 1: the paper's step)")

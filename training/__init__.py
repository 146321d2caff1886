"""Training of the APR, the PAE, the PAE-based RPR and the baseline RPRs (torch; the ``train`` extra).

Steps are functions over explicit paths, ``train_<stage>.main(profile, data_dir, run_dir) -> Path``,
behind ``larpose train`` (``training/cli.py``, torch-free). Recipes live in ``profiles.py``.
"""

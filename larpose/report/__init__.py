"""The reproduction report: OUT/paper-reproduction.md and OUT/figures/*.png, from result files only.

Reads what ``training.reproduce`` leaves (``results``: OUT/runs/<experiment>/results.json, the 100 %
run's per-frame CSV, OUT/runs/invocations.json, OUT/runtime.json); imports no torch, so the report
can be regenerated anywhere (``larpose reproduce --report-only``). Every number of ours comes from
those files; the paper's 7Scenes numbers stand beside them (``paper``, with their sources), and each
comparison sentence is computed from both (``findings``). ``sections`` renders the markdown,
``figures`` the plots (matplotlib), ``reproduction.write_report`` the whole; ``markdown`` holds the
formatting shared with the benchmark report (bench.report). Sections whose runs are missing say
which command fills them.
"""

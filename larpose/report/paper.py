"""The paper's numbers (Shavit & Keller, ICCVW 2025, on 7Scenes) the report sets beside ours, with their sources."""

PAPER_SOURCE = "Shavit & Keller, ICCVW 2025 (shared/seed)"
README_SOURCE = "PAE repository README (shared/research/reference-code.md §5.3)"


PAPER = {
    # Table 1: median position/orientation errors (m / deg), image-based vs PAE-based RPR.
    "table1": {"ResNet34": ((0.22, 9.53), (0.24, 9.38)), "ResNet50": ((0.22, 9.75), (0.23, 9.45)),
               "EfficientNet-B0": ((0.21, 9.36), (0.22, 8.77))},
    # Table 2: mean of medians, (MS-Transformer, with PAE-based RPR) per training fraction.
    "table2": {1.0: ((0.18, 7.28), (0.17, 6.69)), 0.7: ((0.18, 7.56), (0.18, 7.28)),
               0.5: ((0.18, 7.73), (0.18, 7.32)), 0.3: ((0.20, 8.16), (0.19, 7.62))},
    "table2_readme": {1.0: ((0.18, 7.28), (0.17, 6.69)), 0.7: ((0.19, 7.41), (0.18, 7.10)),
                      0.5: ((0.19, 7.73), (0.18, 6.89)), 0.3: ((0.20, 8.19), (0.19, 7.12))},
    # Table 3: iterations from the APR estimate, and the nearest training pose as the start.
    "table3": {"nearest": (0.18, 7.03), 1: (0.17, 6.71), 2: (0.17, 6.70), 3: (0.17, 6.69)},
    # Table 4: RPR encoder layers.
    "table4": {2: (0.17, 6.71), 4: (0.17, 6.86), 6: (0.18, 6.75), 8: (0.18, 7.10)},
    # Runtime section: per-iteration time and model size on a GTX 1080.
    "runtime": {"iteration_ms": 37.0, "model_mb": 86.0},
}

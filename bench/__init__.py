"""``larpose bench``: latency, throughput and memory of the pipeline, in process and over HTTP.

Benchmarks print figures and write JSON, markdown and plots (reports/bench/); they assert nothing
about time. Imports point one way: ``bench -> service, larpose``; lazily, the eager-PyTorch
section (``bench.eager``) imports torch and the training code, and the automatic int8 copy
``export.quantize`` (onnx, no torch).
"""

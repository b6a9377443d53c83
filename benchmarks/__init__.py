"""tetraloc benchmarks (not tests): ``python -m benchmarks [--quick] [--out benchmarks/results]``.

Parts: 1 solvers vs the Cramer-Rao bound (:mod:`benchmarks.crlb`), 2 the file
pipeline vs the bound over SNR (:mod:`benchmarks.pipeline_bound`), 3 against
pyroomacoustics' DOA algorithms in reverberant rooms (:mod:`benchmarks.peers`),
4 speed (solver throughput, file-pipeline real-time factors, sonar speed).
Writes ``latest.json``, ``report.md`` and PNG plots into the output folder.
"""

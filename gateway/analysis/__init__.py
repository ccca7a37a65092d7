"""Re-identification from recordings (paper Sections 2 and 4): inputs, delay and lag, output
gain, ARX (LS/RLS/IV/OE), Laguerre form, stochastic embedding, Eq 18 re-check and re-tune,
result.json and report.html.

Reads only recordings and configs; never imports the daemon, the loop or the simulator. The
per-file entry point for batch jobs is :func:`gateway.analysis.pipeline.analyze_file`.
"""

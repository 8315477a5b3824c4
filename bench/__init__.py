"""Side-by-side benchmarks of jaxctc against CasADi generated C code and batched NumPy.

Run ``python -m bench`` (full, several minutes) or ``python -m bench --smoke`` (tiny sizes).
CasADi is a bench-only dependency (``pip install -e .[bench]``); jaxctc never imports it.
"""

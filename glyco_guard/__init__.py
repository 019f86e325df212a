"""glyco_guard: predictive modular constraint handling for glycosylation in perfusion culture."""
__version__ = "0.1.0"

"""Batch runs: the lock-step vectorised simulator of the same core, campaign files, the results
store, campaign execution and the campaign report."""

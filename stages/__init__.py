"""Stage functions, one module per stage (installed as ``lampflow.stages``); see docs/CONTRACTS.md."""

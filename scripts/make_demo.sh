#!/bin/sh
# Regenerate the committed demo survey examples/demo/ (deterministic: same bytes every run).
set -e
cd "$(dirname "$0")/.."
rm -rf examples/demo
.venv/bin/python -c "from lampflow.synth import write_survey; print(write_survey('demo', 'examples/demo', seed=0))"
du -sh examples/demo

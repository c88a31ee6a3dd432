# The two set-up commands of the README are `make demo` and `make test`.
.PHONY: setup demo test lint
setup:
	bash scripts/setup.sh

demo: setup
	.venv/bin/python run_tum.py

test: setup
	.venv/bin/python -m pytest -q

lint:
	.venv/bin/ruff check .

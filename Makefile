# The two set-up commands of README.md: `make demo` and `make test`.
# `make lock` refreshes uv.lock; `make test-latest` runs the suite against the newest
# releases pyproject.toml allows, in .venv-latest (not the lock).
VENV  := .venv
STAMP := $(VENV)/.ctfix-installed
LATEST := .venv-latest
DEMO_OUT := out/demo
MASTOID_OUT := out/mastoidectomy

.PHONY: demo test test-latest lock bootstrap

$(STAMP): pyproject.toml uv.lock scripts/bootstrap.sh
	@bash scripts/bootstrap.sh

bootstrap: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/ctfix run pipelines/default.toml data/phantom_head.nii.gz -o $(DEMO_OUT)
	$(VENV)/bin/ctfix run pipelines/mastoidectomy.toml data/phantom_head.nii.gz \
		--segmentation data/phantom_head_structures.seg.nrrd -o $(MASTOID_OUT)
	@echo "demo report: $(DEMO_OUT)/report.html (open it in a browser); outputs in $(DEMO_OUT): segment/ (bone.stl, bone.ply, mask.nii.gz, qa/*.png, manifest.json), build/tree.npz, register/ (T_mesh_from_points.json/.tfm, residuals.png), evaluate/ (metrics.json, trajectory.npz, distance.png, ticks.png, path.png)"
	@echo "mastoidectomy report: $(MASTOID_OUT)/report.html; structures/ (<name>.stl/.ply, qa/<name>.png, structures.json), evaluate/ (per-fixture clearance)"

# Lint and format check first, then the suite on every core (pytest-xdist; expensive runs
# are built once per session and shared, see tests/conftest.py), with the 15 slowest tests
# listed. pytest exits 5 when it collected no test: that is a failure here, not a pass.
# Only the plugins the suite uses are loaded: pytest rewrites the asserts of every
# installed plugin's package, and Open3D imports dash (a plugin) at import, which cost
# each worker ~5 s of its start; bytecode is written (pytest caches its rewritten test
# modules) even where PYTHONDONTWRITEBYTECODE is set.
PYTEST_ARGS := -n auto --dist worksteal --durations=15 -p xdist.plugin -p _hypothesis_pytestplugin
define run_suite
	$(1)/bin/ruff check .
	$(1)/bin/ruff format --check .
	@PYTEST_DISABLE_PLUGIN_AUTOLOAD=1 PYTHONDONTWRITEBYTECODE= $(1)/bin/python -m pytest $(PYTEST_ARGS); rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "make test: pytest collected no tests" >&2; exit 1; fi; exit $$rc
endef

test: $(STAMP)
	$(call run_suite,$(VENV))

test-latest:
	@bash scripts/bootstrap.sh --latest
	$(call run_suite,$(LATEST))

# After editing pyproject.toml; `make lock LOCK_FLAGS=--upgrade` moves every pin to the newest release.
lock:
	@"$$(bash scripts/bootstrap.sh --uv)" lock $(LOCK_FLAGS)

# The two set-up commands of README.md: `make demo` and `make test`.
VENV  := .venv
STAMP := $(VENV)/.ctfix-installed
DEMO_OUT := out/demo
MASTOID_OUT := out/mastoidectomy

.PHONY: demo test bootstrap

$(STAMP): pyproject.toml scripts/bootstrap.sh
	@bash scripts/bootstrap.sh

bootstrap: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/ctfix run pipelines/default.toml data/phantom_head.nii.gz -o $(DEMO_OUT)
	$(VENV)/bin/ctfix run pipelines/mastoidectomy.toml data/phantom_head.nii.gz \
		--segmentation data/phantom_head_structures.seg.nrrd -o $(MASTOID_OUT)
	@echo "demo report: $(DEMO_OUT)/report.html (open it in a browser); outputs in $(DEMO_OUT): segment/ (bone.stl, bone.ply, mask.nii.gz, qa/*.png, manifest.json), build/tree.npz, register/ (T_mesh_from_points.json/.tfm, residuals.png), evaluate/ (metrics.json, trajectory.npz, distance.png, ticks.png, path.png)"
	@echo "mastoidectomy report: $(MASTOID_OUT)/report.html; structures/ (<name>.stl/.ply, qa/<name>.png, structures.json), evaluate/ (per-fixture clearance)"

# Lint and format check first; pytest exits 5 when it collected no test: that is a
# failure here, not a pass.
test: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	@$(VENV)/bin/python -m pytest; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "make test: pytest collected no tests" >&2; exit 1; fi; exit $$rc

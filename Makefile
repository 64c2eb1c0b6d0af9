# The two set-up commands of README.md: `make demo` and `make test`.
VENV  := .venv
STAMP := $(VENV)/.ctfix-installed
DEMO_OUT := out/demo

.PHONY: demo test bootstrap

$(STAMP): pyproject.toml scripts/bootstrap.sh
	@bash scripts/bootstrap.sh

bootstrap: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/ctfix segment data/phantom_head.nii.gz -o $(DEMO_OUT)/segment
	$(VENV)/bin/ctfix build $(DEMO_OUT)/segment/bone.ply -o $(DEMO_OUT)/tree.npz
	$(VENV)/bin/ctfix phantom-scan $(DEMO_OUT)/segment/bone.ply -o $(DEMO_OUT)/scan/points.ply --rotation-deg 30 --outliers 0.05
	$(VENV)/bin/ctfix register $(DEMO_OUT)/segment/bone.ply $(DEMO_OUT)/scan/points.ply -o $(DEMO_OUT)/register
	$(VENV)/bin/ctfix simulate $(DEMO_OUT)/tree.npz -o $(DEMO_OUT)/simulate --scenario random --duration 3
	@echo "demo outputs in $(DEMO_OUT): segment/ (bone.stl, bone.ply, mask.nii.gz, qa/*.png, manifest.json), tree.npz, scan/, register/, simulate/"

# pytest exits 5 when it collected no test: that is a failure here, not a pass.
test: $(STAMP)
	@$(VENV)/bin/python -m pytest; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "make test: pytest collected no tests" >&2; exit 1; fi; exit $$rc

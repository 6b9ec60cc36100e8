# mitsuface — set-up, demo and tests on a fresh Debian machine.
PY      ?= python3
VENV    := .venv
VPY     := $(VENV)/bin/python
STAMP   := $(VENV)/.setup-done
LLVM    := /usr/lib/x86_64-linux-gnu/libLLVM.so.19.1
ANNY_WHEEL := anny==0.6.2

.PHONY: setup demo test test-all clean-venv llvm

setup: $(STAMP)

# Dr.Jit's LLVM backend aborts on Debian's LLVM 15/16 ("Cannot select: f32 = fminimum");
# LLVM 19 (Debian package libllvm19) works. mitsuface selects it explicitly at import.
llvm:
	@if [ ! -e "$(LLVM)" ] && [ -z "$$MITSUFACE_LIBLLVM" ]; then \
	  if [ "$$(id -u)" = 0 ]; then \
	    echo "make setup: installing Debian libllvm19 for Dr.Jit"; \
	    (apt-get install -y -qq libllvm19 >/dev/null 2>&1 || (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libllvm19)); \
	  else \
	    echo "make setup: Dr.Jit needs libLLVM 17+; run 'sudo apt-get install libllvm19' or set MITSUFACE_LIBLLVM=/path/to/libLLVM.so"; exit 2; \
	  fi; \
	fi

$(STAMP): pyproject.toml requirements-mediapipe.txt tools/check_opencv.py tools/fetch_assets.py | llvm
	@$(MAKE) --no-print-directory llvm
	test -x $(VPY) || $(PY) -m venv $(VENV)
	$(VPY) -m pip install -q --upgrade pip
	$(VPY) -m pip install -q -e '.[test]'
	# mediapipe without its declared opencv-contrib-python (GUI build): one OpenCV only, the
	# headless contrib build from pyproject.toml; its real runtime deps are in pyproject.toml.
	$(VPY) -m pip install -q --no-deps -r requirements-mediapipe.txt
	$(VPY) tools/check_opencv.py --fix
	$(VPY) tools/fetch_assets.py
	touch $(STAMP)

demo: setup
	$(VENV)/bin/mitsuface demo --out runs/demo

test: setup
	$(VPY) -m pytest -q --durations=15

test-all: setup
	$(VPY) -m pytest -q -m ''

clean-venv:
	rm -rf $(VENV)

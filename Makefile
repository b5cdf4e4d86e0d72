# videomvs developer targets. `make demo` and `make test` set everything up from nothing.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
EXTRAS ?= test,viz,recon,rerun,train,onnx,capture
# Furniture models and photos of `--world rooms` (Debian packages), and the sweethome3d jar (floor/wall textures),
# extracted from its .deb without installing it (the package would pull Java).
ASSET_PKGS := sweethome3d-furniture plasma-workspace-wallpapers gnome-backgrounds ufoai-textures
SH3D_JAR := $(VENV)/share/sweethome3d/sweethome3d.jar

.PHONY: venv system-deps demo test bench clean

# Open3D's wheel needs libusb at import time, `--world rooms` reads $(ASSET_PKGS):
# install them when apt is available and they are missing.
system-deps:
	@if ! ldconfig -p 2>/dev/null | grep -q libusb-1.0; then \
	  if command -v apt-get >/dev/null 2>&1; then \
	    echo "installing libusb-1.0-0 (needed by open3d)"; \
	    (apt-get install -y -q libusb-1.0-0 >/dev/null 2>&1 || (apt-get update -q >/dev/null 2>&1 && apt-get install -y -q libusb-1.0-0 >/dev/null 2>&1)) || \
	      echo "warning: could not install libusb-1.0-0; 'videomvs fuse' will say how to fix it"; \
	  fi; \
	fi
	@missing=""; for p in $(ASSET_PKGS); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  if command -v apt-get >/dev/null 2>&1; then \
	    echo "installing$$missing (furniture and photos for --world rooms)"; \
	    (DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends $$missing >/dev/null 2>&1 || \
	      (apt-get update -q >/dev/null 2>&1 && \
	       DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends $$missing >/dev/null 2>&1)) || \
	      echo "warning: could not install$$missing; --world rooms will be unavailable (the procedural world stays)"; \
	  else \
	    echo "warning:$$missing not installed and no apt-get; --world rooms will be unavailable (the procedural world stays)"; \
	  fi; \
	fi

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	# torch first, pinned, so nothing later can pull a CUDA build
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e ".[$(EXTRAS)]"
	@touch $(STAMP)

# Only the jar of the sweethome3d package: `apt-get download` needs no root; retried on each `make` until it works.
$(SH3D_JAR): | $(STAMP)
	@if command -v apt-get >/dev/null 2>&1 && command -v dpkg-deb >/dev/null 2>&1; then \
	  echo "extracting sweethome3d.jar (textures for --world rooms) to $(@D)"; \
	  tmp=$$(mktemp -d) && chmod 755 "$$tmp" && \
	  ( cd "$$tmp" && \
	    (apt-get download -q sweethome3d >/dev/null 2>&1 || \
	      (apt-get update -q >/dev/null 2>&1 && apt-get download -q sweethome3d >/dev/null 2>&1)) && \
	    dpkg-deb -x sweethome3d_*.deb x ) && \
	  mkdir -p $(@D) && cp "$$tmp/x/usr/share/sweethome3d/sweethome3d.jar" $@.tmp && mv $@.tmp $@ || \
	    echo "warning: could not get sweethome3d.jar; --world rooms will have no floor/wall textures"; \
	  rm -rf "$$tmp" $@.tmp; \
	else \
	  echo "warning: no apt-get/dpkg-deb to fetch sweethome3d.jar; --world rooms will have no floor/wall textures"; \
	fi

venv: system-deps $(STAMP) $(SH3D_JAR)

demo: venv
	$(VENV)/bin/videomvs demo

test: venv
	$(PY) -m pytest -q

bench: venv
	$(VENV)/bin/videomvs bench

clean:
	rm -rf $(VENV) build dist src/*.egg-info

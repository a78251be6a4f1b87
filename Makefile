# Two commands do all the set-up on a fresh machine:
#   make demo   - the full simulated teleoperation session with emulated thimbles
#   make test   - the whole test suite
# Both create .venv from requirements.lock (exact pins) when it is missing or stale.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo test env lint experiments wiring wiring-check lock clean sshd deploy pi-check mcap-node browser ros2-env

# openssh-server for hil_tests/test_deploy_ssh.py (the test starts its own sshd on 127.0.0.1).
# Installed only by `make test`, only when missing and only as root; `make demo` never needs it.
SSHD_VERSION ?= 1:9.2p1-2+deb12u10

$(STAMP): requirements.lock pyproject.toml firmware/pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check -r requirements.lock
	$(PY) -m pip install --quiet --disable-pip-version-check --no-deps --no-build-isolation -e firmware -e .
	touch $(STAMP)

env: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/thimble-host demo

test: $(STAMP) sshd mcap-node browser ros2-env
	$(PY) -m pytest

# Debian's Chromium (headless) and Tesseract OCR for tests/test_live_view.py, which opens the
# live view's web page and reads the entity names it shows. Installed only by `make test`,
# only when missing and only as root (pinned; the candidate, loudly, when a pin is gone).
CHROMIUM_VERSION ?= 156.0.8078.149-1~deb12u1
TESSERACT_VERSION ?= 5.3.0-2
TESSERACT_ENG_VERSION ?= 1:4.1.0-2
browser:
	@if [ -x /usr/bin/chromium ] && [ -x /usr/bin/tesseract ]; then exit 0; fi; \
	if [ "$$(id -u)" != 0 ]; then \
	  echo "browser: chromium/tesseract missing and not root: tests/test_live_view.py will skip"; \
	  exit 0; fi; \
	export DEBIAN_FRONTEND=noninteractive; \
	pkgs=""; \
	for pv in chromium=$(CHROMIUM_VERSION) tesseract-ocr=$(TESSERACT_VERSION) \
	          tesseract-ocr-eng=$(TESSERACT_ENG_VERSION); do \
	  p=$${pv%%=*}; v=$${pv#*=}; \
	  if ! apt-cache policy $$p | grep -qF " $$v "; then apt-get update -q || true; fi; \
	  if ! apt-cache policy $$p | grep -qF " $$v "; then \
	    v=$$(apt-cache policy $$p | sed -n 's/^ *Candidate: *//p'); \
	    echo "WARNING: $$p $${pv#*=} is no longer in the archive; installing $$v"; fi; \
	  pkgs="$$pkgs $$p=$$v"; done; \
	apt-get install -y -q --no-install-recommends $$pkgs

# A second, independent MCAP reader for the recording tests (tests/mcap_node: @mcap/core, the
# TypeScript library Foxglove uses), installed from its package-lock.json (exact versions).
MCAP_NODE := tests/mcap_node
# (the stamp is a file of the installed package itself, so a removed node_modules reinstalls)
MCAP_NODE_STAMP := $(MCAP_NODE)/node_modules/@mcap/support/package.json
$(MCAP_NODE_STAMP): $(MCAP_NODE)/package.json $(MCAP_NODE)/package-lock.json
	@if ! command -v npm >/dev/null; then \
	  echo "mcap-node: npm missing: tests/bridge/test_recording_foxglove.py will skip"; exit 0; fi; \
	cd $(MCAP_NODE) && npm ci --no-audit --no-fund --ignore-scripts --loglevel=error && \
	touch node_modules/@mcap/support/package.json

mcap-node: $(MCAP_NODE_STAMP)

# The ROS 2 node's own venv (docs/ros2.md): rclpy, Fast DDS and the message packages, ROS 2
# Kilted wheels from PyPI, at the exact versions of requirements-ros2.lock (complete, so
# installed without resolving). `run|demo --ros2`, `thimble-host ros2 ...` and
# `--operator ros2:...` run their ROS 2 node with this venv's python when the project's own
# has no rclpy; tests/ros2 use it. Only `make test` and `make ros2-env` install it.
ROS2_VENV := .venv-ros2
ROS2_STAMP := $(ROS2_VENV)/.installed
$(ROS2_STAMP): requirements-ros2.lock
	test -x $(ROS2_VENV)/bin/python || $(PYTHON) -m venv $(ROS2_VENV)
	$(ROS2_VENV)/bin/python -m pip install --quiet --disable-pip-version-check --no-deps \
	  -r requirements-ros2.lock
	touch $(ROS2_STAMP)

ros2-env: $(ROS2_STAMP)

# Debian's openssh-server at a pinned version (falls back to the candidate, loudly, when the
# archive no longer has the pin). policy-rc.d answering 101 keeps apt from starting an sshd on
# port 22 (the test runs its own on a loopback port); an existing policy-rc.d is left alone.
sshd:
	@if [ -x /usr/sbin/sshd ]; then exit 0; fi; \
	if [ "$$(id -u)" != 0 ]; then \
	  echo "sshd: /usr/sbin/sshd missing and not root: hil_tests/test_deploy_ssh.py will skip"; \
	  exit 0; fi; \
	export DEBIAN_FRONTEND=noninteractive; \
	if ! apt-cache policy openssh-server | grep -qF " $(SSHD_VERSION) "; then \
	  apt-get update -q || true; fi; \
	want="openssh-server=$(SSHD_VERSION)"; \
	if ! apt-cache policy openssh-server | grep -qF " $(SSHD_VERSION) "; then \
	  cand=$$(apt-cache policy openssh-server | sed -n 's/^ *Candidate: *//p'); \
	  echo "##################################################################"; \
	  echo "WARNING: openssh-server $(SSHD_VERSION) is no longer in the archive;"; \
	  echo "WARNING: installing the candidate $$cand instead (update SSHD_VERSION)"; \
	  echo "##################################################################"; \
	  want="openssh-server=$$cand"; fi; \
	made_policy=0; \
	if [ ! -e /usr/sbin/policy-rc.d ]; then \
	  printf '#!/bin/sh\nexit 101\n' > /usr/sbin/policy-rc.d; chmod 755 /usr/sbin/policy-rc.d; \
	  made_policy=1; fi; \
	apt-get install -y -q --no-install-recommends "$$want"; rc=$$?; \
	if [ $$made_policy = 1 ]; then rm -f /usr/sbin/policy-rc.d; fi; \
	exit $$rc

# install or update pi-thimble on a Pi over SSH (docs/deploy.md):
#   make deploy TARGET=pi@thimble1 CONFIG=my-thimble.toml [DEPLOY_ARGS="--identity ~/.ssh/pi"]
deploy: $(STAMP)
	@test -n "$(TARGET)" || { echo "usage: make deploy TARGET=user@host [CONFIG=file.toml] [DEPLOY_ARGS=...]"; exit 2; }
	$(VENV)/bin/thimble-host deploy $(TARGET) $(if $(CONFIG),--config $(CONFIG)) $(DEPLOY_ARGS)

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/mypy -p pi_thimble -p host -p sim

experiments: $(STAMP)
	$(PY) scripts/run_experiments.py

# redraw docs/wiring/ from the default device config (or check that it is up to date)
wiring: $(STAMP)
	$(PY) scripts/gen_wiring.py

wiring-check: $(STAMP)
	$(PY) scripts/gen_wiring.py --check

lock:
	{ echo "# Exact versions for a fresh machine (host + dev tools). Regenerate with: make lock"; \
	  $(PY) -m pip freeze --all --exclude-editable | grep -v -E '^(pi-thimble|thimble-host|pip)=='; \
	} > requirements.lock.new
	mv requirements.lock.new requirements.lock

clean:
	rm -rf $(VENV) $(ROS2_VENV) out .pytest_cache

# the one-Pi service on arm64 Debian Bookworm (debootstrap + qemu-user-static/binfmt, root file
# system cached per machine in /var/cache/pi-thimble/pi-check, or ~/.cache/pi-thimble as a user),
# commanded by an x86 host process on 127.0.0.1
pi-check: $(STAMP)
	PY=$(PY) scripts/pi_check.sh

# Two commands do all the set-up on a fresh machine:
#   make demo   - the full simulated teleoperation session with emulated thimbles
#   make test   - the whole test suite
# Both create .venv from requirements.lock (exact pins) when it is missing or stale.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo test soak env lint experiments wiring wiring-check lock clean sshd deploy pi-check \
	mcap-node node browser systemd-analyze test-tools ros2-env

# `make test` installs, as root on a fresh Debian 12 machine, the Debian packages its tests
# need, each only when its tool is missing, at a pinned version (the candidate, with a loud
# warning, when the archive no longer has the pin): scripts/apt_pinned.sh. As another user it
# says which tests will skip (and fail under CI=true, conftest.py).
APT_PINNED := sh scripts/apt_pinned.sh
# hil_tests/test_deploy_ssh.py: an sshd on 127.0.0.1 that the test starts itself
SSHD_VERSION ?= 1:9.2p1-2+deb12u10
# tests/test_live_view.py: headless Chromium and Tesseract OCR read the live view's page
# (Chromium pulls in systemd: pinned in that install too, so the systemd pin always holds)
CHROMIUM_VERSION ?= 156.0.8078.159-1~deb12u1
TESSERACT_VERSION ?= 5.3.0-2
TESSERACT_ENG_VERSION ?= 1:4.1.0-2
# tests/bridge/test_recording_foxglove.py: Node.js and npm run the second MCAP reader
NODEJS_VERSION ?= 18.20.4+dfsg-1~deb12u3
NPM_VERSION ?= 9.2.0~ds1-1
# tests/firmware/test_systemd_unit.py: `systemd-analyze verify` and `security`
SYSTEMD_VERSION ?= 252.39-1~deb12u2

# The venv's packages are installed by uv (its pin is in requirements.lock; pip installs that
# one wheel first): the same exact pins as pip would install, in about 5 s instead of 35 s.
# uv trusts the system's certificate store (as pip does), and should uv fail for any reason
# pip installs the same pins instead.
UV := $(VENV)/bin/uv
UV_INSTALL := UV_SYSTEM_CERTS=1 $(UV) pip install --quiet
PIP_INSTALL := -m pip install --quiet --disable-pip-version-check
$(STAMP): requirements.lock pyproject.toml firmware/pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) $(PIP_INSTALL) "$$(grep -E '^uv==' requirements.lock)"
	$(UV_INSTALL) --python $(PY) -r requirements.lock || { \
	  echo "uv failed: installing requirements.lock with pip"; \
	  $(PY) $(PIP_INSTALL) -r requirements.lock; }
	$(UV_INSTALL) --python $(PY) --no-deps --no-build-isolation -e firmware -e . || { \
	  echo "uv failed: installing the two packages with pip"; \
	  $(PY) $(PIP_INSTALL) --no-deps --no-build-isolation -e firmware -e .; }
	touch $(STAMP)

env: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/thimble-host demo

test-tools: sshd mcap-node browser systemd-analyze ros2-env

# Two parts (conftest.py), on 3 xdist workers: first the live view's browser, which no
# real-time test may run beside, with long tests beside it (`heavy` marker); then the
# real-time tests (`realtime` marker) one at a time on one worker at the normal scheduling
# policy, with every other test on the other workers under SCHED_IDLE, so that it only gets
# the CPU the real-time ones leave idle. Both parts always run; the target fails if either did.
PYTEST_WORKERS ?= 3
PYTEST_ARGS := -n $(PYTEST_WORKERS) --dist loadgroup --no-loadscope-reorder --durations=10
test: $(STAMP) test-tools
	@rc=0; \
	echo "== make test, part 1 of 2: the live view's browser, and long tests beside it"; \
	$(PY) -m pytest $(PYTEST_ARGS) -m "heavy and not soak" || rc=$$?; \
	echo "== make test, part 2 of 2: the real-time tests, the rest beside them at SCHED_IDLE"; \
	THIMBLE_TEST_REST_IDLE=1 $(PY) -m pytest $(PYTEST_ARGS) -m "not heavy and not soak" || rc=$$?; \
	exit $$rc

# The soak: hil_tests/test_soak.py (marker `soak`, left out of `make test` for its length)
# with a steady window of SOAK_S seconds; `.ci/run` runs it after `make test`.
SOAK_S ?= 300
soak: $(STAMP)
	THIMBLE_SOAK_S=$(SOAK_S) $(PY) -m pytest -p no:xdist hil_tests/test_soak.py

browser:
	@if [ -x /usr/bin/chromium ] && [ -x /usr/bin/tesseract ]; then exit 0; fi; \
	$(APT_PINNED) chromium/tesseract tests/test_live_view.py chromium=$(CHROMIUM_VERSION) \
	  tesseract-ocr=$(TESSERACT_VERSION) tesseract-ocr-eng=$(TESSERACT_ENG_VERSION) \
	  systemd=$(SYSTEMD_VERSION)

systemd-analyze:
	@if command -v systemd-analyze >/dev/null; then exit 0; fi; \
	$(APT_PINNED) systemd-analyze tests/firmware/test_systemd_unit.py systemd=$(SYSTEMD_VERSION)

node:
	@if command -v node >/dev/null && command -v npm >/dev/null; then exit 0; fi; \
	$(APT_PINNED) node/npm tests/bridge/test_recording_foxglove.py \
	  nodejs=$(NODEJS_VERSION) npm=$(NPM_VERSION)

# A second, independent MCAP reader for the recording tests (tests/mcap_node: @mcap/core, the
# TypeScript library Foxglove uses), installed from its package-lock.json (exact versions).
MCAP_NODE := tests/mcap_node
# (the stamp is a file of the installed package itself, so a removed node_modules reinstalls)
MCAP_NODE_STAMP := $(MCAP_NODE)/node_modules/@mcap/support/package.json
$(MCAP_NODE_STAMP): $(MCAP_NODE)/package.json $(MCAP_NODE)/package-lock.json | node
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
$(ROS2_STAMP): requirements-ros2.lock | $(STAMP)
	test -x $(ROS2_VENV)/bin/python || $(PYTHON) -m venv $(ROS2_VENV)
	$(UV_INSTALL) --python $(ROS2_VENV)/bin/python --no-deps -r requirements-ros2.lock || { \
	  echo "uv failed: installing requirements-ros2.lock with pip"; \
	  $(ROS2_VENV)/bin/python $(PIP_INSTALL) --no-deps -r requirements-ros2.lock; }
	touch $(ROS2_STAMP)

ros2-env: $(ROS2_STAMP)

# openssh-server with a policy-rc.d answering 101, so apt starts no sshd on port 22
sshd:
	@if [ -x /usr/sbin/sshd ]; then exit 0; fi; \
	SERVICE_POLICY=1 $(APT_PINNED) sshd hil_tests/test_deploy_ssh.py \
	  openssh-server=$(SSHD_VERSION)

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

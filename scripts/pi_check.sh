#!/usr/bin/env bash
# make pi-check: the one-Pi service on the Pi's platform (arm64 Debian Bookworm under
# qemu-user), commanded across architectures by an x86 host process on 127.0.0.1.
#
# 1. (root) installs debootstrap and qemu-user-static at pinned versions when missing, mounts
#    binfmt_misc and registers qemu-aarch64 (flag F) when it is not registered;
# 2. builds an arm64 Bookworm root file system with debootstrap (cached in $PI_CHECK_DIR; a
#    finished one is reused), installs in it exactly what docs/deploy.md tells a user to
#    install (apt line), makes the venv and installs firmware/requirements-pi.lock and the Pi
#    wheel built from firmware/;
# 3. runs `pi-thimble run` there with a two-thimble emulated config listening on a free
#    loopback port, and scripts/pi_check_host.py here (x86): it discovers both thimbles,
#    commands them and checks their States; the arm64 service is stopped by its pid.
set -euo pipefail

ROOT=$(cd "$(dirname "$0")/.." && pwd)
PY=${PY:-$ROOT/.venv/bin/python}
# the root file system is cached per machine, not per checkout (a fresh clone reuses it)
if [ "$(id -u)" = 0 ]; then CACHE_BASE=/var/cache/pi-thimble; else
  CACHE_BASE=${XDG_CACHE_HOME:-$HOME/.cache}/pi-thimble; fi
DIR=${PI_CHECK_DIR:-$CACHE_BASE/pi-check}
FS=$DIR/rootfs-bookworm-arm64
MIRROR=${PI_CHECK_MIRROR:-http://deb.debian.org/debian}
DEBOOTSTRAP_VERSION=${DEBOOTSTRAP_VERSION:-1.0.128+nmu2+deb12u2}
QEMU_VERSION=${QEMU_VERSION:-1:7.2+dfsg-7+deb12u18+b3}
# what docs/deploy.md tells a user to install on the Pi (keep in step with it)
PI_APT="python3-venv i2c-tools gpiod build-essential python3-dev"
T0=$(date +%s)
say() { printf '[pi-check %4ss] %s\n' "$(( $(date +%s) - T0 ))" "$*"; }

# ---- 1. host tools
if ! command -v debootstrap >/dev/null || [ ! -x /usr/bin/qemu-aarch64-static ]; then
  [ "$(id -u)" = 0 ] || { echo "pi-check: debootstrap / qemu-user-static missing and not root"; exit 1; }
  export DEBIAN_FRONTEND=noninteractive
  apt-cache policy debootstrap | grep -qF " $DEBOOTSTRAP_VERSION " || apt-get update -q
  apt-get install -y -q --no-install-recommends "debootstrap=$DEBOOTSTRAP_VERSION" \
    "qemu-user-static=$QEMU_VERSION"
fi
if [ ! -e /proc/sys/fs/binfmt_misc/register ]; then
  [ "$(id -u)" = 0 ] || { echo "pi-check: binfmt_misc not mounted and not root"; exit 1; }
  mount -t binfmt_misc binfmt_misc /proc/sys/fs/binfmt_misc
fi
if [ ! -e /proc/sys/fs/binfmt_misc/qemu-aarch64 ]; then
  [ "$(id -u)" = 0 ] || { echo "pi-check: qemu-aarch64 not registered with binfmt and not root"; exit 1; }
  # ELF64 little-endian, e_machine = 0xb7 (AArch64); F: the interpreter is opened now, so it
  # works inside the chroot too
  printf '%s' ':qemu-aarch64:M::\x7fELF\x02\x01\x01\x00\x00\x00\x00\x00\x00\x00\x00\x00\x02\x00\xb7\x00:\xff\xff\xff\xff\xff\xff\xff\x00\xff\xff\xff\xff\xff\xff\xff\xff\xfe\xff\xff\xff:/usr/bin/qemu-aarch64-static:F' \
    > /proc/sys/fs/binfmt_misc/register
  say "binfmt: qemu-aarch64 registered"
fi

mounted=()
cleanup() {
  for ((i=${#mounted[@]}-1; i>=0; i--)); do umount -l "${mounted[$i]}" 2>/dev/null || true; done
}
trap cleanup EXIT
bind() { mkdir -p "$FS$1"; mount --bind "$1" "$FS$1"; mounted+=("$FS$1"); }
in_fs() { chroot "$FS" /usr/bin/env -i PATH=/usr/sbin:/usr/bin:/sbin:/bin HOME=/root LANG=C.UTF-8 "$@"; }

# ---- 2. the root file system (cached)
mkdir -p "$DIR"
if [ ! -e "$FS/.pi-check-debootstrap" ]; then
  rm -rf "$FS"
  say "debootstrap arm64 bookworm from $MIRROR (first run: a few minutes)"
  debootstrap --arch=arm64 --variant=minbase bookworm "$FS" "$MIRROR" > "$DIR/debootstrap.log" 2>&1 \
    || { tail -n 30 "$DIR/debootstrap.log"; exit 1; }
  touch "$FS/.pi-check-debootstrap"
fi
bind /proc; bind /dev; bind /dev/pts; bind /sys
cp /etc/resolv.conf "$FS/etc/resolv.conf"
say "target: $(in_fs uname -m), Debian $(cat "$FS/etc/debian_version")"
if [ ! -e "$FS/.pi-check-apt" ]; then
  say "apt (docs/deploy.md): $PI_APT"
  in_fs apt-get update -q > "$DIR/apt.log" 2>&1
  in_fs env DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends $PI_APT \
    >> "$DIR/apt.log" 2>&1 || { tail -n 30 "$DIR/apt.log"; exit 1; }
  touch "$FS/.pi-check-apt"
fi
wheeldir=$(mktemp -d)
# built from a temporary copy of firmware/ (as thimble-host deploy does): nothing is written
# into the checkout
"$PY" -c 'import sys; from pathlib import Path
from host.ops.deploy import build_wheel, firmware_source
build_wheel(firmware_source(), Path(sys.argv[1]))' "$wheeldir"
whl=$(basename "$wheeldir"/pi_thimble-*.whl)
mkdir -p "$FS/opt/pi-check"
cp "$wheeldir/$whl" "$ROOT/firmware/requirements-pi.lock" "$FS/opt/pi-check/"
rm -rf "$wheeldir"
# the host's pip trust settings carry over (a CA bundle named by PIP_CERT, REQUESTS_CA_BUNDLE
# or SSL_CERT_FILE, e.g. behind a TLS-inspecting proxy); nothing else of the host's pip config
pipenv=()
cert=${PIP_CERT:-${REQUESTS_CA_BUNDLE:-${SSL_CERT_FILE:-}}}
if [ -n "$cert" ] && [ -r "$cert" ]; then
  cp "$cert" "$FS/opt/pi-check/ca.pem"
  pipenv=(PIP_CERT=/opt/pi-check/ca.pem)
fi
lock_sum=$(sha256sum "$ROOT/firmware/requirements-pi.lock" | cut -c1-16)
if [ "$(cat "$FS/opt/pi-check/.lock" 2>/dev/null || true)" != "$lock_sum" ]; then
  say "venv + firmware/requirements-pi.lock (arm64 wheels; spidev compiled there)"
  in_fs rm -rf /opt/pi-check/venv
  in_fs python3 -m venv /opt/pi-check/venv
  in_fs env "${pipenv[@]}" /opt/pi-check/venv/bin/pip install --quiet \
    --disable-pip-version-check -r /opt/pi-check/requirements-pi.lock > "$DIR/pip.log" 2>&1 || { tail -n 30 "$DIR/pip.log"; exit 1; }
  echo "$lock_sum" > "$FS/opt/pi-check/.lock"
fi
in_fs /opt/pi-check/venv/bin/pip install --quiet --disable-pip-version-check --no-deps \
  --force-reinstall "/opt/pi-check/$whl"
say "installed $whl on arm64: $(in_fs /opt/pi-check/venv/bin/pi-thimble --version)"

# ---- 3. the service there, the host here
port=$("$PY" -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
"$PY" "$ROOT/scripts/pi_check_host.py" --write-config "$FS/opt/pi-check/rig.toml" --port "$port"
# not through in_fs (a function: backgrounded it would be a subshell): chroot execs env, env
# execs the service, so $! is the service itself and the SIGTERM below reaches it
chroot "$FS" /usr/bin/env -i PATH=/usr/sbin:/usr/bin:/sbin:/bin HOME=/root LANG=C.UTF-8 \
  /opt/pi-check/venv/bin/pi-thimble run --config /opt/pi-check/rig.toml \
  > "$DIR/service.log" 2>&1 &
svc=$!
rc=0
"$PY" "$ROOT/scripts/pi_check_host.py" --port "$port" --pid "$svc" || rc=$?
kill -TERM "$svc" 2>/dev/null || true
for _ in $(seq 150); do kill -0 "$svc" 2>/dev/null || break; sleep 0.1; done
if kill -0 "$svc" 2>/dev/null; then
  kill -KILL "$svc" 2>/dev/null || true
  say "service did not stop on SIGTERM within 15 s: killed"
  rc=1
fi
svc_rc=0
wait "$svc" 2>/dev/null || svc_rc=$?
tail -n 4 "$DIR/service.log"
grep -q "servos released" "$DIR/service.log" || { say "service log: no clean shutdown"; rc=1; }
say "service exit code $svc_rc"
if [ "$rc" != 0 ]; then say "FAILED"; exit "$rc"; fi
say "OK: arm64 service (qemu-user) <-> x86 host on 127.0.0.1"

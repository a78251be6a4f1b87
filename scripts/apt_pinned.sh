#!/bin/sh
# Install Debian packages at pinned versions for `make test` (called by the Makefile):
#   scripts/apt_pinned.sh WHAT TEST PKG=VERSION...
# WHAT names the tool for the messages, TEST the test file that needs it.
# - Only as root; as another user it prints what will skip (and fail under CI=true) and
#   exits 0, so a plain `make test` still runs everything else.
# - A pin no longer in the archive falls back to apt's candidate with a loud warning (update
#   the pin in the Makefile); `apt-get update` runs once, only when a pin is not known.
# - SERVICE_POLICY=1: a policy-rc.d answering 101 keeps apt from starting the package's
#   service (an sshd on port 22); an existing policy-rc.d is left alone.
set -u
what=$1 test=$2
shift 2
if [ "$(id -u)" != 0 ]; then
  echo "$what: missing and not root: $test will skip (and fail under CI=true)"
  exit 0
fi
export DEBIAN_FRONTEND=noninteractive
has() { apt-cache policy "$1" 2>/dev/null | grep -qF " $2 "; }
updated=0
want=""
for pv in "$@"; do
  p=${pv%%=*} v=${pv#*=}
  if ! has "$p" "$v" && [ $updated = 0 ]; then
    apt-get update -q || echo "WARNING: apt-get update failed"
    updated=1
  fi
  if ! has "$p" "$v"; then
    cand=$(apt-cache policy "$p" | sed -n 's/^ *Candidate: *//p')
    echo "##################################################################"
    echo "WARNING: $p $v is no longer in the archive;"
    echo "WARNING: installing the candidate $cand instead (update the pin in the Makefile)"
    echo "##################################################################"
    v=$cand
  fi
  want="$want $p=$v"
done
made_policy=0
if [ "${SERVICE_POLICY:-0}" = 1 ] && [ ! -e /usr/sbin/policy-rc.d ]; then
  printf '#!/bin/sh\nexit 101\n' > /usr/sbin/policy-rc.d
  chmod 755 /usr/sbin/policy-rc.d
  made_policy=1
fi
# shellcheck disable=SC2086  # $want is a list of words
apt-get install -y -q --no-install-recommends $want
rc=$?
[ $made_policy = 1 ] && rm -f /usr/sbin/policy-rc.d
exit $rc

#!/usr/bin/env bash
# Best-effort: make PostgreSQL's server binaries available for the RDB sweep test (idempotent).
# The test starts its own throw-away cluster (initdb in a temp dir, loopback port) and skips
# itself when the binaries are missing, so failure here never fails `make test`.
set -uo pipefail

if command -v initdb >/dev/null 2>&1 || ls /usr/lib/postgresql/*/bin/initdb >/dev/null 2>&1; then
  echo "ensure_postgres: PostgreSQL server binaries found."
  exit 0
fi
if ! command -v apt-get >/dev/null 2>&1; then
  echo "ensure_postgres: no apt-get; install PostgreSQL's server (initdb, pg_ctl) to run the RDB sweep test." >&2
  exit 0
fi
SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo -n"
if $SUDO true 2>/dev/null; then
  $SUDO apt-get update -qq >/dev/null 2>&1
  if DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq postgresql >/dev/null 2>&1; then
    # Debian's package starts a system cluster; the test uses its own, so stop that one.
    $SUDO pg_ctlcluster --help >/dev/null 2>&1 && $SUDO service postgresql stop >/dev/null 2>&1
    echo "ensure_postgres: installed Debian's postgresql."
    exit 0
  fi
fi
echo "ensure_postgres: could not install postgresql; the PostgreSQL sweep test will be skipped." >&2
exit 0

#!/usr/bin/env bash
# One entry point that also does all set-up on a fresh machine.
#   ./run.sh demo        the main job: synthetic capture, bootstrapping round, browser UI
#   ./run.sh test        the test suite (pytest arguments may follow)
#   ./run.sh ARGS...     any other mvboot command
set -euo pipefail
cd "$(dirname "$0")"
VENV=.venv
stamp="$VENV/.mvboot-installed"
if [ ! -x "$VENV/bin/mvboot" ] || [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
  echo "setting up $VENV (first run only) ..." >&2
  python3 -m venv "$VENV"
  "$VENV/bin/pip" install -q --upgrade pip
  # torch first, at its pinned (CPU) version, so that no other package pulls another build, such as a CUDA one.
  "$VENV/bin/pip" install -q torch==2.13.0
  "$VENV/bin/pip" install -q -e '.[test]'
  # MediaPipe's hand networks (the default d0) come from the registry's mediapipe wheel, converted to torch.
  "$VENV/bin/mvboot" models fetch mediapipe >&2 || { echo "run.sh: could not fetch the MediaPipe models" >&2; exit 1; }
  touch "$stamp"
fi
# Browser tests drive Debian's chromium headless.
need_browser() { [ -x /usr/bin/chromium ] || { echo "installing chromium ..." >&2;
  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium) >&2; }; }
# Store tests also run against a throwaway PostgreSQL server (tests/postgres.py): Debian's postgresql package
# (MVBOOT_TEST_POSTGRES=0 skips those tests, and the install).
need_postgres() { [ "${MVBOOT_TEST_POSTGRES:-1}" = 0 ] || compgen -G "/usr/lib/postgresql/*/bin/initdb" >/dev/null || command -v initdb >/dev/null || {
  echo "installing postgresql ..." >&2
  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq postgresql) >&2; }; }
cmd="${1:-demo}"
[ $# -gt 0 ] && shift
case "$cmd" in
  test) need_browser; need_postgres; exec "$VENV/bin/python" -m pytest "$@" ;;
  *) exec "$VENV/bin/mvboot" "$cmd" "$@" ;;
esac

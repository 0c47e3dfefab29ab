#!/usr/bin/env bash
# Print the path of a Python >= 3.12 interpreter (LeRobot 0.6.1 needs it).
# Order: $VIPER_PYTHON, python3.12/python3.13/python3 on PATH, then pyenv installs (oldest first).
set -u
ok() { "$1" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 12) else 1)' 2>/dev/null; }
for cand in "${VIPER_PYTHON:-}" python3.12 python3.13 python3; do
  [ -n "$cand" ] || continue
  path=$(command -v "$cand" 2>/dev/null) || continue
  if ok "$path"; then echo "$path"; exit 0; fi
done
if command -v pyenv >/dev/null 2>&1; then
  for v in $(pyenv versions --bare 2>/dev/null | sort -V); do
    for exe in "$(pyenv root)/versions/$v/bin/python3" "$(pyenv root)/versions/$v/bin/python"; do
      if [ -x "$exe" ] && ok "$exe"; then echo "$exe"; exit 0; fi
    done
  done
fi
echo "error: no Python >= 3.12 found (set VIPER_PYTHON=/path/to/python3.12)" >&2
exit 1

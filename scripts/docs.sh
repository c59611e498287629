#!/usr/bin/env bash
# Build the documentation site (docs/, mkdocs.yml) into site/ in strict mode: a broken link, a
# missing page or an unresolved API reference fails the build. Extra arguments go to mkdocs.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
py="${VENV:-$root/.venv}/bin/python"
NO_MKDOCS_2_WARNING=1 "$py" -m mkdocs build --strict --site-dir "${SITE:-site}" "$@"

#!/usr/bin/env bash
# Render a few pages of the documentation site to PNG with headless Chromium, to look at them.
#   bash docs/screenshots.sh [OUTDIR]        (default /tmp/jaxctc-docs-shots)
# Needs chromium (Debian: apt-get install -y chromium) and the [docs] extra (pip install -e ".[docs]").
# The site loads MathJax (the notebooks' LaTeX) from unpkg.com; on a machine without network set
# MATHJAX_DIR to a local MathJax 3 "es5" folder (e.g. from `npm pack mathjax@3`), which the
# screenshots then use instead.
set -euo pipefail
cd "$(dirname "$0")/.."
out="${1:-/tmp/jaxctc-docs-shots}"
site="$(mktemp -d)"
mkdir -p "$out"
NO_MKDOCS_2_WARNING=1 python -m mkdocs build --strict --quiet --site-dir "$site"
if [ -n "${MATHJAX_DIR:-}" ]; then
  cp -r "$MATHJAX_DIR" "$site/_mathjax"
  grep -rl "https://unpkg.com/mathjax@3/es5/" "$site" --include=*.html \
    | xargs sed -i "s#https://unpkg.com/mathjax@3/es5/#/_mathjax/#g"
fi
port="$(python -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')"
python -m http.server "$port" --bind 127.0.0.1 --directory "$site" >/dev/null 2>&1 &
server=$!
trap 'kill "$server"; rm -rf "$site"' EXIT
sleep 1
shot() {  # shot NAME PATH [HEIGHT]
  chromium --headless --no-sandbox --disable-gpu --disable-quic --no-first-run \
    --disable-background-networking --disable-component-update --disable-sync \
    --hide-scrollbars --user-data-dir="$(mktemp -d)" --virtual-time-budget=5000 \
    --window-size="1280,${3:-1600}" --screenshot="$out/$1.png" "http://127.0.0.1:$port/$2" 2>/dev/null
  echo "$out/$1.png"
}
shot docs_index ""
shot docs_howto_closed_loop "how-to/closed-loop/"
shot docs_api_closed_loop "api/closed-loop/" 2400
shot docs_tutorial_01 "tutorials/01_crane_ctc/" 2000
shot docs_theory "theory/"
shot docs_cli "cli/"
shot docs_api_models "api/models/" 3000
shot docs_performance "performance/"

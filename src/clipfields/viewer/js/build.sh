#!/bin/sh
# Rebuild the vendored three.js bundle the viewer page loads. Needs node + npm (npm registry).
# The output is committed, so users and CI never run this.
set -eu
cd "$(dirname "$0")"
npm install --no-audit --no-fund --ignore-scripts=false
npx esbuild entry.js --bundle --minify --format=esm --legal-comments=none \
  --banner:js="/* three.js r187 + OrbitControls, MIT License, see three.LICENSE.txt. Built by viewer/js/build.sh. */" \
  --outfile=../static/three.bundle.min.js
cp node_modules/three/LICENSE ../static/three.LICENSE.txt
rm -rf node_modules package-lock.json
ls -l ../static/three.bundle.min.js

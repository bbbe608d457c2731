#!/usr/bin/env bash
# Khronos' glTF-Validator (the npm package gltf-validator) into a folder: bash .ci/gltf_validator.sh DIR
#
# .ci/run installs it into $ROOT/.ci-node and exports SHAPESPACE_GLTF_VALIDATOR_DIR=$ROOT/.ci-node
# (the tests that validate the .glb heads run it with node from there). node and npm come from
# apt (nodejs npm) when missing. Prints the installed version.
set -euo pipefail
DIR=${1:?usage: bash .ci/gltf_validator.sh DIR}
VERSION=2.0.0-dev.3.10   # the newest on npm (npm view gltf-validator versions), December 2026
if ! command -v npm >/dev/null 2>&1 || ! command -v node >/dev/null 2>&1; then
  SUDO=""
  if [ "$(id -u)" -ne 0 ]; then SUDO=sudo; fi
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends nodejs npm
fi
rm -rf "$DIR"
mkdir -p "$DIR"
npm install --prefix "$DIR" --no-audit --no-fund --loglevel=error "gltf-validator@$VERSION" >/dev/null
node -e "const v = require(process.argv[1]); console.log('gltf-validator', v.version(), 'in', process.argv[2], '/ node', process.version)" \
  "$DIR/node_modules/gltf-validator" "$DIR"

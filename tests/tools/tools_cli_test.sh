#!/usr/bin/env bash
# The command-line contract of blurr-make-checkpoint and blurr-act: a real checkpoint round trip,
# JSON output that parses, and exit code 2 (with a message) for every kind of bad argument or file.
set -u
bin_dir="$1"
work="$(mktemp -d)"
trap 'rm -rf "${work}"' EXIT
failures=0
passes=0

expect_rc() {  # expect_rc <rc> <description> <command...>
  local want="$1" what="$2"
  shift 2
  "$@" >"${work}/out" 2>"${work}/err"
  local got=$?
  if [[ ${got} -ne ${want} ]]; then
    echo "FAIL: ${what}: exit ${got}, want ${want}"
    sed 's/^/  | /' "${work}/err" | head -5
    failures=$((failures + 1))
  elif [[ ${want} -eq 2 && ! -s "${work}/err" ]]; then
    echo "FAIL: ${what}: exit 2 without a message"
    failures=$((failures + 1))
  else
    passes=$((passes + 1))
  fi
}

make_ckpt="${bin_dir}/blurr-make-checkpoint"
act="${bin_dir}/blurr-act"

expect_rc 0 "write a lerobot-layout f32 checkpoint" \
  "${make_ckpt}" --preset pi0-tiny --seed 3 --layout lerobot --dtype f32 --out "${work}/ckpt"
expect_rc 0 "act on it" "${act}" --checkpoint "${work}/ckpt" --quiet --repeat 2
grep -q "chunk:" "${work}/out" || { echo "FAIL: no chunk printed"; failures=$((failures + 1)); }
expect_rc 0 "json output" "${act}" --checkpoint "${work}/ckpt" --json --steps 2 --prefix_reuse none
/usr/bin/python3 -c 'import json,sys; j=json.load(open(sys.argv[1])); assert len(j["actions"]) == j["horizon"] * j["action_dim"], j' \
  "${work}/out" || { echo "FAIL: JSON output does not parse or has the wrong size"; failures=$((failures + 1)); }
# The same weights generated in memory give the same chunk as the f32 checkpoint on disk.
"${act}" --checkpoint "${work}/ckpt" --json --noise_seed 5 >"${work}/a.json" 2>/dev/null
"${act}" --synthetic pi0-tiny --seed 3 --json --noise_seed 5 >"${work}/b.json" 2>/dev/null
/usr/bin/python3 -c 'import json,sys; a,b=(json.load(open(p))["actions"] for p in sys.argv[1:]); assert a == b' \
  "${work}/a.json" "${work}/b.json" || { echo "FAIL: disk and in-memory synthetic weights differ"; failures=$((failures + 1)); }

"${bin_dir}/blurr-make-checkpoint" --preset pi0-tiny --seed 1 --out "${work}/png_src" >/dev/null 2>&1
printf 'P6\n4 3\n255\n' >"${work}/tiny.ppm"; head -c 36 /dev/urandom >>"${work}/tiny.ppm"
expect_rc 0 "a PPM image file" "${act}" --synthetic pi0-tiny --quiet --image "base_0_rgb=${work}/tiny.ppm"

expect_rc 2 "unknown flag" "${act}" --no_such_flag
expect_rc 2 "bad flag value" "${act}" --synthetic pi0-tiny --repeat=abc
expect_rc 2 "no weights" "${act}"
expect_rc 2 "both weight sources" "${act}" --synthetic pi0-tiny --checkpoint "${work}/ckpt"
expect_rc 2 "missing checkpoint dir" "${act}" --checkpoint "${work}/nope"
expect_rc 2 "unknown model preset" "${act}" --synthetic pi9
expect_rc 2 "unknown inference preset" "${act}" --synthetic pi0-tiny --preset fastest
expect_rc 2 "bad option value" "${act}" --synthetic pi0-tiny --attention sparse
expect_rc 2 "steps out of range" "${act}" --synthetic pi0-tiny --steps 51
expect_rc 2 "bad device" "${act}" --synthetic pi0-tiny --device tpu
expect_rc 2 "missing image file" "${act}" --synthetic pi0-tiny --image "base_0_rgb=${work}/none.png"
expect_rc 2 "image flag without camera" "${act}" --synthetic pi0-tiny --image "${work}/tiny.ppm"
head -c 100 /dev/urandom >"${work}/garbage.png"
expect_rc 2 "corrupt image file" "${act}" --synthetic pi0-tiny --image "base_0_rgb=${work}/garbage.png"
expect_rc 2 "unknown camera" "${act}" --synthetic pi0-tiny --image "top=${work}/tiny.ppm"
expect_rc 2 "wrong state length" "${act}" --synthetic pi0-tiny --state 1,2
expect_rc 2 "non-numeric state" "${act}" --synthetic pi0-tiny --state 1,x
expect_rc 2 "empty instruction" "${act}" --synthetic pi0-tiny --instruction "   "
expect_rc 2 "stray positional argument" "${act}" --synthetic pi0-tiny extra
head -c 64 /dev/urandom >"${work}/ckpt/model.safetensors"
expect_rc 2 "corrupt checkpoint" "${act}" --checkpoint "${work}/ckpt"
expect_rc 2 "make-checkpoint without --out" "${make_ckpt}" --preset pi0-tiny
expect_rc 2 "make-checkpoint bad layout" "${make_ckpt}" --preset pi0-tiny --layout jax --out "${work}/x"

echo "tools_cli: ${passes} passed, ${failures} failed"
[[ ${failures} -eq 0 ]]

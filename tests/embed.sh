#!/bin/bash
# The engine as a library, the way an application gets it (README, "Embedding the engine"):
#   1. `cmake --install` the build into a fresh prefix;
#   2. build tests/embed (the README's example) against it with find_package(scalehp) and run
#      it on the bundled sample on both backends: the hands must be the CLI's;
#   3. build it again with pkg-config's flags alone: the same hands; every installed header
#      compiles on its own with those flags;
#   4. the installed `scalehp` must read videos through its installed module and the installed
#      model (share/scalehp/models);
#   5. configure tests/embed again with the engine as a subproject (add_subdirectory).
# usage: embed.sh BUILD_DIR SOURCE_DIR WORK_DIR
set -euo pipefail
build=$1 src=$2 work=$3
rm -rf "$work" && mkdir -p "$work"
fail() { echo "FAIL: $*" >&2; exit 1; }
quiet() { "$@" > "$work/log" 2>&1 || { cat "$work/log"; fail "$*"; }; }

prefix=$work/prefix
quiet cmake --install "$build" --prefix "$prefix"
for f in include/scalehp/scalehp.h lib/cmake/scalehp/scalehpConfig.cmake share/scalehp/models/scalehp-small.safetensors bin/scalehp; do
  [ -e "$prefix/$f" ] || fail "cmake --install left out $f"
done

# C++14 asked for (a compiler's default, as clang 14's is): the package raises it to the
# C++17 its headers need.
quiet cmake -S "$src/tests/embed" -B "$work/app" -DCMAKE_PREFIX_PATH="$prefix" -DCMAKE_BUILD_TYPE=Release \
  -DCMAKE_CXX_STANDARD=14
quiet cmake --build "$work/app"
ldd "$work/app/hands" > "$work/ldd"  # (grep -q on a pipe would end ldd early: a pipefail)
grep -q "$prefix/lib.*/libscalehp.so" "$work/ldd" || { cat "$work/ldd"; fail "hands does not load the installed libscalehp.so"; }

model=$prefix/share/scalehp/models/scalehp-small.safetensors
image=$src/models/samples/two_hands.jpg K=$src/models/samples/two_hands_K.json
"$build/scalehp" infer "$image" --K-json "$K" --backend cpu --model "$model" --json 2> /dev/null > "$work/cli.json"
want=$(/usr/bin/python3 -c 'import json,sys
for h in json.load(open(sys.argv[1]))["hands"]: print("%.1f %.1f %.1f" % tuple(v * 1e3 for v in h["root_cam"]))' "$work/cli.json")
[ -n "$want" ] || fail "scalehp infer found no hand on the sample"
for backend in cpu vulkan; do
  "$work/app/hands" "$model" "$image" "$K" $backend > "$work/$backend.txt" || { cat "$work/$backend.txt"; fail "hands $backend"; }
  grep -q "^solve_hands agrees$" "$work/$backend.txt" || fail "hands $backend: no solve_hands check"
  got=$(awk '/^hand /{print $4, $5, $6}' "$work/$backend.txt")
  echo "hands on $backend: $(head -1 "$work/$backend.txt")"
  # The same engine on the same input: equal to the print's 0.1 mm on the CPU, within 1 mm on Vulkan.
  /usr/bin/python3 - "$backend" "$want" "$got" <<'PY' || fail "hands on $backend differ from scalehp infer's"
import sys
backend, want, got = sys.argv[1], sys.argv[2].split("\n"), sys.argv[3].split("\n")
tol = 0.051 if backend == "cpu" else 1.0
ok = len(want) == len(got) and all(abs(float(a) - float(b)) <= tol
                                   for w, g in zip(want, got) for a, b in zip(w.split(), g.split()))
print(("" if ok else "MISMATCH ") + f"roots (mm) want {want} got {got}")
sys.exit(0 if ok else 1)
PY
done

# Bad input through the library: InputError (exit 2 here) naming the file.
rc=0; "$work/app/hands" "$model" "$work/none.jpg" "$K" cpu > /dev/null 2> "$work/err" || rc=$?
[ $rc = 2 ] && grep -q "none.jpg: cannot open the image file" "$work/err" || { cat "$work/err"; fail "a missing image gave exit $rc"; }

# The same program built with pkg-config's flags alone (a Makefile's way).
export PKG_CONFIG_PATH=$(dirname "$(find "$prefix" -name scalehp.pc)")
libdir=$(pkg-config --variable=libdir scalehp)
quiet c++ -std=c++17 -O1 "$src/tests/embed/hands.cpp" -o "$work/hands-pc" $(pkg-config --cflags --libs scalehp) \
  -Wl,-rpath,"$libdir"
"$work/hands-pc" "$model" "$image" "$K" cpu > "$work/pc.txt" || { cat "$work/pc.txt"; fail "hands built with pkg-config"; }
cmp -s <(grep -v "^cpu" "$work/pc.txt") <(grep -v "^cpu" "$work/cpu.txt") ||
  { diff "$work/pc.txt" "$work/cpu.txt"; fail "hands built with pkg-config differs"; }
echo "hands built with pkg-config: the same hands"
# Every installed header compiles on its own with those flags (an application includes any).
for h in "$prefix"/include/scalehp/*.h; do
  echo "#include <scalehp/$(basename "$h")>" | c++ -std=c++17 -x c++ -fsyntax-only $(pkg-config --cflags scalehp) - \
    2> "$work/err" || { cat "$work/err"; fail "the installed $(basename "$h") does not compile on its own"; }
done
# What a header declares is usable with it alone: to_json's nlohmann::json was an incomplete type.
printf '#include <scalehp/scalehp.h>\nint main() { return int(scalehp::to_json(scalehp::HandResult{}).dump().size()); }\n' |
  c++ -std=c++17 -x c++ -fsyntax-only $(pkg-config --cflags scalehp) - 2> "$work/err" ||
  { cat "$work/err"; fail "to_json(HandResult) cannot be used with <scalehp/scalehp.h> alone"; }

# The installed binary reads video through its installed module (lib/scalehp).
/usr/bin/python3 - "$work/clip.avi" "$image" <<'PY'
import sys, cv2
frame = cv2.imread(sys.argv[2])
w = cv2.VideoWriter(sys.argv[1], cv2.VideoWriter_fourcc(*"MJPG"), 10, (frame.shape[1], frame.shape[0]))
for _ in range(3):
    w.write(frame)
w.release()
PY
"$prefix/bin/scalehp" infer "$work/clip.avi" --K-json "$K" --backend cpu --json > "$work/clip.json" 2> "$work/err" ||
  { cat "$work/err"; fail "the installed scalehp could not read a video"; }
/usr/bin/python3 -c 'import json,sys; r=json.load(open(sys.argv[1]))["images"]; assert len(r) == 3 and all("hands" in f for f in r), r' \
  "$work/clip.json" || fail "the installed scalehp did not give the video's 3 frames"
echo "installed scalehp: a video's 3 frames through lib/scalehp/libscalehp_video.so"

# A BMP is decoded through the installed image-codec module (lib/scalehp), by the installed
# binary and by the application alike: the same hands as from the JPEG.
/usr/bin/python3 -c 'import sys, cv2; cv2.imwrite(sys.argv[2], cv2.imread(sys.argv[1]))' "$image" "$work/sample.bmp"
LD_DEBUG=files "$prefix/bin/scalehp" infer "$work/sample.bmp" --K-json "$K" --backend cpu --json \
  > "$work/bmp.json" 2> "$work/err" || { cat "$work/err"; fail "the installed scalehp could not read a BMP"; }
grep -q "file=$prefix/.*/scalehp/libscalehp_imgcodecs.so" "$work/err" ||
  { grep imgcodecs "$work/err"; fail "the installed scalehp did not load its installed libscalehp_imgcodecs.so"; }
LD_DEBUG=files "$work/app/hands" "$model" "$work/sample.bmp" "$K" cpu > "$work/bmp.txt" 2> "$work/err" ||
  { cat "$work/err"; fail "hands could not read a BMP"; }
grep -q "file=$prefix/.*/scalehp/libscalehp_imgcodecs.so" "$work/err" ||
  { grep imgcodecs "$work/err"; fail "hands did not load the installed libscalehp_imgcodecs.so"; }
cmp -s <(grep -v "^cpu" "$work/bmp.txt") <(grep -v "^cpu" "$work/cpu.txt") ||
  { diff "$work/bmp.txt" "$work/cpu.txt"; fail "hands on the BMP differ from hands on the JPEG"; }
echo "installed scalehp and hands: a BMP through lib/scalehp/libscalehp_imgcodecs.so"

# An installed library never loads a module from the build tree it was built in: a copy of
# the prefix without its module, outside the build tree, says the module does not load.
moved=$(mktemp -d)/moved
trap 'rm -rf "$(dirname "$moved")"' EXIT
cp -a "$prefix" "$moved"
rm "$moved"/lib*/scalehp/libscalehp_imgcodecs.so
rc=0; LD_DEBUG=files LD_LIBRARY_PATH="$(dirname "$(find "$moved" -name 'libscalehp.so*' | head -1)")" \
  "$work/app/hands" "$moved/share/scalehp/models/scalehp-small.safetensors" "$work/sample.bmp" "$K" cpu \
  > /dev/null 2> "$work/err" || rc=$?
grep -q "$moved/lib.*/libscalehp.so" "$work/err" || { grep libscalehp "$work/err"; fail "hands did not load the moved libscalehp.so"; }
grep -q "file=$build/libscalehp_imgcodecs.so" "$work/err" && fail "the moved library loaded the build tree's libscalehp_imgcodecs.so"
[ $rc != 0 ] && grep -q "libscalehp_imgcodecs.so.*does not load" "$work/err" ||
  { grep -v "^ *[0-9]*:" "$work/err"; fail "a BMP without the module gave exit $rc"; }
echo "moved library without its module: the BMP refused, nothing loaded from the build tree"

# The installed binary's default model is the installed one: damage it and the run must say so.
printf 'not a model' > "$model"
if SCALEHP_MODEL= "$prefix/bin/scalehp" infer "$image" --K-json "$K" --backend cpu > /dev/null 2> "$work/err"; then
  fail "the installed scalehp ran without its (damaged) installed model"
fi
grep -q "$prefix/share/scalehp/models/scalehp-small.safetensors" "$work/err" || { cat "$work/err"; fail "the installed scalehp did not read the installed model"; }

quiet cmake -S "$src/tests/embed" -B "$work/sub" -DSCALEHP_SOURCE="$src"
cmake --build "$work/sub" --target help > "$work/targets"
grep -q scalehp_tests "$work/targets" && fail "a subproject build configures the engine's tests"
grep -q "\.\.\. hands$" "$work/targets" || fail "the subproject build has no target hands"
grep -q "\.\.\. scalehp_shared$" "$work/targets" || fail "the subproject build has no engine library"
echo "embedding: installed package, both backends and add_subdirectory configure: ok"

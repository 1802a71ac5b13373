# GoogleTest suite (one binary, every tests/*.cpp) and the Python reference's
# pytest suite, both under ctest.
include(GoogleTest)
file(GLOB TEST_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/*.cpp)
add_executable(scalehp_tests ${TEST_SOURCES})
# imgcodecs: the decoders' tests compare with cv::imdecode; videoio: VideoWriter (infer_cli_test.cpp)
target_link_libraries(scalehp_tests PRIVATE scalehp_engine GTest::gtest GTest::gtest_main opencv_imgcodecs
                      opencv_videoio)
target_compile_definitions(scalehp_tests PRIVATE SCALEHP_TEST_DATA="${CMAKE_CURRENT_SOURCE_DIR}/data"
                           SCALEHP_CLI="$<TARGET_FILE:scalehp>")
add_dependencies(scalehp_tests scalehp)
gtest_discover_tests(scalehp_tests
  PROPERTIES ENVIRONMENT "SCALEHP_VALIDATION=1;XDG_RUNTIME_DIR=/tmp"
  DISCOVERY_TIMEOUT 60)

# The suite less the CLI tests, which run the CPU backend or repeat what the Vulkan tests
# check: what the runs below repeat as other devices would.
set(VULKAN_TESTS_FILTER "-InferCli.*:CliSolveEval.*:Cli.*:Version.*")

# The parsers of files users hand the engine (images, model files, .npy, eval's JSON lists),
# compiled again with AddressSanitizer and UndefinedBehaviorSanitizer and fed mutated files
# (tests/sanitized).
# Where the toolchain cannot link sanitized code, the test is left out with a note.
include(CheckCXXSourceCompiles)
set(SANITIZE_FLAGS -fsanitize=address,undefined -fno-sanitize-recover=all -fno-omit-frame-pointer)
string(REPLACE ";" " " CMAKE_REQUIRED_FLAGS "${SANITIZE_FLAGS}")
set(CMAKE_REQUIRED_LINK_OPTIONS ${SANITIZE_FLAGS})
check_cxx_source_compiles("int main() { return 0; }" SCALEHP_HAVE_SANITIZERS)
unset(CMAKE_REQUIRED_FLAGS)
unset(CMAKE_REQUIRED_LINK_OPTIONS)
if(SCALEHP_HAVE_SANITIZERS)
  add_executable(scalehp_sanitized_parsers sanitized/parsers_fuzz_test.cpp
                 ${PROJECT_SOURCE_DIR}/engine/image.cpp ${PROJECT_SOURCE_DIR}/engine/model_file.cpp
                 ${PROJECT_SOURCE_DIR}/engine/npy.cpp ${PROJECT_SOURCE_DIR}/engine/file_bytes.cpp
                 ${PROJECT_SOURCE_DIR}/engine/tensor.cpp ${PROJECT_SOURCE_DIR}/engine/hand_json.cpp
                 ${PROJECT_SOURCE_DIR}/engine/metrics.cpp ${PROJECT_SOURCE_DIR}/engine/solver.cpp
                 ${PROJECT_SOURCE_DIR}/engine/json_parse.cpp)
  target_include_directories(scalehp_sanitized_parsers PRIVATE ${PROJECT_SOURCE_DIR}/engine)
  target_include_directories(scalehp_sanitized_parsers SYSTEM PRIVATE ${OpenCV_INCLUDE_DIRS})
  target_compile_options(scalehp_sanitized_parsers PRIVATE ${SANITIZE_FLAGS} -O1)
  target_link_options(scalehp_sanitized_parsers PRIVATE ${SANITIZE_FLAGS})
  target_link_libraries(scalehp_sanitized_parsers PRIVATE GTest::gtest GTest::gtest_main nlohmann_json::nlohmann_json
                        Eigen3::Eigen opencv_core opencv_imgcodecs opencv_imgproc JPEG::JPEG PNG::PNG
                        ${CMAKE_DL_LIBS})
  target_compile_definitions(scalehp_sanitized_parsers PRIVATE
                             SCALEHP_IMGCODECS_BUILD_PATH="${SCALEHP_IMGCODECS_BUILD_PATH}"
                             SCALEHP_BUILD_DIR="${PROJECT_BINARY_DIR}")
  add_dependencies(scalehp_sanitized_parsers scalehp_imgcodecs)
  target_compile_definitions(scalehp_sanitized_parsers PRIVATE SCALEHP_TEST_DATA="${CMAKE_CURRENT_SOURCE_DIR}/data")
  add_test(NAME sanitized.parsers COMMAND scalehp_sanitized_parsers --gtest_brief=1)
  # Leak checking stops threads with ptrace, which containers often forbid; leaks are not
  # what this test is for.
  set_tests_properties(sanitized.parsers PROPERTIES ENVIRONMENT "ASAN_OPTIONS=detect_leaks=0" TIMEOUT 600)
else()
  message(STATUS "sanitizers cannot be linked here: sanitized.parsers is left out")
endif()

# The Vulkan tests again at lavapipe's other subgroup sizes (4 and 16 lanes).
foreach(bits 128 512)
  add_test(NAME vulkan.lavapipe_${bits}_bits
           COMMAND ${CMAKE_CURRENT_SOURCE_DIR}/at_lavapipe_width.sh ${bits} $<TARGET_FILE:scalehp>
                   $<TARGET_FILE:scalehp_tests> ${PROJECT_BINARY_DIR}/cache-lavapipe-${bits}
                   ${VULKAN_TESTS_FILTER})
  set_tests_properties(vulkan.lavapipe_${bits}_bits PROPERTIES
    ENVIRONMENT "SCALEHP_VALIDATION=1;XDG_RUNTIME_DIR=/tmp" SKIP_RETURN_CODE 77 TIMEOUT 1200)
endforeach()

# The Vulkan tests again as a discrete GPU with a 256-byte offset alignment runs them:
# every upload and readback through staging copies, every binding 256-byte aligned.
add_test(NAME vulkan.staging_align256
         COMMAND scalehp_tests --gtest_brief=1 --gtest_filter=${VULKAN_TESTS_FILTER})
set_tests_properties(vulkan.staging_align256 PROPERTIES ENVIRONMENT
  "SCALEHP_VALIDATION=1;XDG_RUNTIME_DIR=/tmp;SCALEHP_FORCE_STAGING=1;SCALEHP_MIN_ALIGNMENT=256" TIMEOUT 1200)

# Python tests: tools/python and tools/synth carry their own tests/ folders.
file(GLOB_RECURSE PY_TESTS CONFIGURE_DEPENDS ${PROJECT_SOURCE_DIR}/tools/*/tests/test_*.py)
if(PY_TESTS)
  find_program(SYSTEM_PYTHON /usr/bin/python3 NO_DEFAULT_PATH)
  foreach(t IN LISTS PY_TESTS)
    get_filename_component(stem ${t} NAME_WE)
    get_filename_component(dir ${t} DIRECTORY)
    get_filename_component(pkg ${dir} DIRECTORY)
    get_filename_component(pkgname ${pkg} NAME)
    add_test(NAME py.${pkgname}.${stem}
             COMMAND /usr/bin/python3 -m pytest -q -p no:cacheprovider ${t}
             WORKING_DIRECTORY ${PROJECT_SOURCE_DIR})
    set_tests_properties(py.${pkgname}.${stem} PROPERTIES
      ENVIRONMENT "SCALEHP_CLI=$<TARGET_FILE:scalehp>;PYTHONDONTWRITEBYTECODE=1;OMP_NUM_THREADS=2")
  endforeach()
endif()

# The engine as an application embeds it: installed and found with find_package, or added
# with add_subdirectory (tests/embed).
add_test(NAME embed.install_and_subproject
         COMMAND ${CMAKE_CURRENT_SOURCE_DIR}/embed.sh ${PROJECT_BINARY_DIR} ${PROJECT_SOURCE_DIR}
                 ${PROJECT_BINARY_DIR}/embed-test)
set_tests_properties(embed.install_and_subproject PROPERTIES
  ENVIRONMENT "SCALEHP_VALIDATION=1;XDG_RUNTIME_DIR=/tmp" TIMEOUT 900)

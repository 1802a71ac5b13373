# Finds every dependency and fails with the Debian package that provides it.

macro(scalehp_require found what package)
  if(NOT ${found})
    message(FATAL_ERROR "${what} not found: install the Debian package '${package}' "
                        "(or run tools/setup.sh, which installs everything).")
  endif()
endmacro()

find_package(Vulkan QUIET)
scalehp_require(Vulkan_FOUND "Vulkan headers and loader" "libvulkan-dev")
if(NOT EXISTS "${Vulkan_INCLUDE_DIR}/vulkan/vulkan.hpp")
  message(FATAL_ERROR "vulkan.hpp not found: install the Debian package 'libvulkan-dev'.")
endif()

find_program(GLSLANG_VALIDATOR glslangValidator)
scalehp_require(GLSLANG_VALIDATOR "glslangValidator (GLSL to SPIR-V compiler)" "glslang-tools")

find_package(Eigen3 3.3 QUIET NO_MODULE)
scalehp_require(Eigen3_FOUND "Eigen 3" "libeigen3-dev")

find_package(nlohmann_json 3 QUIET)
scalehp_require(nlohmann_json_FOUND "nlohmann-json" "nlohmann-json3-dev")

find_package(OpenCV QUIET COMPONENTS core imgproc imgcodecs videoio)
scalehp_require(OpenCV_FOUND "OpenCV" "libopencv-dev")

# The libraries OpenCV decodes JPEG and PNG with; the engine decodes those with
# them itself, to hear their warnings and errors (engine/image.cpp).
find_package(JPEG QUIET)
scalehp_require(JPEG_FOUND "libjpeg" "libjpeg-dev")
find_package(PNG QUIET)
scalehp_require(PNG_FOUND "libpng" "libpng-dev")

find_path(STB_INCLUDE_DIR stb_image.h PATH_SUFFIXES stb)
scalehp_require(STB_INCLUDE_DIR "stb_image.h" "libstb-dev")

find_package(Threads REQUIRED)

if(SCALEHP_BUILD_TESTS)
  find_package(GTest QUIET)
  scalehp_require(GTest_FOUND "GoogleTest" "libgtest-dev")
endif()

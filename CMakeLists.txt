cmake_minimum_required(VERSION 3.22)
project(scalehp VERSION 0.1.0 LANGUAGES C CXX)

# ScaleHP on Vulkan: engine library, compute shaders embedded as SPIR-V, the
# `scalehp` command-line tool and the tests. Every dependency comes from
# Debian's archive; tools/setup.sh installs them.

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_EXPORT_COMPILE_COMMANDS ON)
# As a subproject (add_subdirectory), the parent project's build type and test choice stand.
if(PROJECT_IS_TOP_LEVEL AND NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE Release CACHE STRING "Build type" FORCE)
endif()

option(SCALEHP_BUILD_TESTS "Build the GoogleTest suite" ${PROJECT_IS_TOP_LEVEL})
option(SCALEHP_NATIVE "Compile the CPU backend for this machine's instruction set (-march=native)" ON)

include(GNUInstallDirs)
include(cmake/Dependencies.cmake)
include(cmake/EmbedShaders.cmake)

if(SCALEHP_NATIVE AND CMAKE_CXX_COMPILER_ID MATCHES "GNU|Clang")
  add_compile_options(-march=native)
endif()
if(CMAKE_CXX_COMPILER_ID MATCHES "GNU|Clang")
  add_compile_options(-Wall -Wextra -Wno-unused-parameter)
endif()

# Shaders: every shaders/*.comp becomes an embedded SPIR-V blob, looked up by the
# op's name at run time (nothing is read from disk).
file(GLOB SCALEHP_SHADERS CONFIGURE_DEPENDS ${PROJECT_SOURCE_DIR}/shaders/*.comp)
scalehp_embed_shaders(scalehp_shaders "${SCALEHP_SHADERS}")

add_subdirectory(engine)
add_subdirectory(tools/scalehp)

if(SCALEHP_BUILD_TESTS)
  enable_testing()
  add_subdirectory(tests)
endif()

# The engine library: Vulkan runtime, graph and scheduler, model building,
# solver and metrics (engine/), and one unit per op with its Eigen reference and
# its Vulkan dispatch (kernels/).
file(GLOB ENGINE_SOURCES CONFIGURE_DEPENDS
     ${CMAKE_SOURCE_DIR}/engine/*.cpp
     ${CMAKE_SOURCE_DIR}/kernels/*.cpp)

# OBJECT, not STATIC: kernels/*.cpp register their ops from static
# initializers that nothing references by name, which a static archive would
# drop at link time.
add_library(scalehp_engine OBJECT ${ENGINE_SOURCES})
target_include_directories(scalehp_engine PUBLIC ${CMAKE_SOURCE_DIR}/engine ${CMAKE_SOURCE_DIR}/kernels
                           ${CMAKE_SOURCE_DIR} ${STB_INCLUDE_DIR})
target_link_libraries(scalehp_engine
  PUBLIC Vulkan::Vulkan Eigen3::Eigen nlohmann_json::nlohmann_json opencv_core opencv_imgproc opencv_imgcodecs Threads::Threads
  PRIVATE scalehp_shaders)
target_include_directories(scalehp_engine SYSTEM PUBLIC ${OpenCV_INCLUDE_DIRS})
target_compile_definitions(scalehp_engine PUBLIC SCALEHP_VERSION="${PROJECT_VERSION}"
                           SCALEHP_SOURCE_DIR="${CMAKE_SOURCE_DIR}")
# Vulkan structs are initialized as `VkFooInfo x{VK_STRUCTURE_TYPE_FOO_INFO};`.
if(CMAKE_CXX_COMPILER_ID MATCHES "GNU|Clang")
  target_compile_options(scalehp_engine PRIVATE -Wno-missing-field-initializers)
  # GCC 12 reports false positives inside its own AVX-512 intrinsics (Eigen).
  if(CMAKE_CXX_COMPILER_ID STREQUAL "GNU")
    target_compile_options(scalehp_engine PUBLIC -Wno-maybe-uninitialized)
  endif()
endif()

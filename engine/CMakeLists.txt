# The engine library: Vulkan runtime, graph and scheduler, model building,
# solver and metrics (engine/), and one unit per op with its Eigen reference and
# its Vulkan dispatch (kernels/).
file(GLOB ENGINE_SOURCES CONFIGURE_DEPENDS
     ${PROJECT_SOURCE_DIR}/engine/*.cpp
     ${PROJECT_SOURCE_DIR}/kernels/*.cpp)

# OBJECT, not STATIC: kernels/*.cpp register their ops from static
# initializers that nothing references by name, which a static archive would
# drop at link time.
add_library(scalehp_engine OBJECT ${ENGINE_SOURCES})
target_include_directories(scalehp_engine PUBLIC ${PROJECT_SOURCE_DIR}/engine ${PROJECT_SOURCE_DIR}/kernels
                           ${PROJECT_SOURCE_DIR} ${STB_INCLUDE_DIR})
target_link_libraries(scalehp_engine
  PUBLIC Vulkan::Vulkan Eigen3::Eigen nlohmann_json::nlohmann_json opencv_core opencv_imgproc
         JPEG::JPEG PNG::PNG Threads::Threads ${CMAKE_DL_LIBS}
  PRIVATE scalehp_shaders)

# OpenCV's imgcodecs is a module the engine loads on the first image that needs it (every
# format but JPEG and PNG; engine/codecs/scalehp_imgcodecs.h): linked in, resolving GDAL and
# the hundred libraries it brings took ~90 ms at every start of every command.
add_library(scalehp_imgcodecs MODULE ${CMAKE_CURRENT_SOURCE_DIR}/codecs/scalehp_imgcodecs.cpp)
set_target_properties(scalehp_imgcodecs PROPERTIES LIBRARY_OUTPUT_DIRECTORY ${PROJECT_BINARY_DIR} PREFIX "lib")
target_include_directories(scalehp_imgcodecs SYSTEM PRIVATE ${OpenCV_INCLUDE_DIRS})
target_link_libraries(scalehp_imgcodecs PRIVATE opencv_imgcodecs opencv_core)
install(TARGETS scalehp_imgcodecs LIBRARY DESTINATION ${CMAKE_INSTALL_LIBDIR}/scalehp)
add_dependencies(scalehp_engine scalehp_imgcodecs)
# Where the module is installed, and the build tree's (the tests' binaries), for an engine
# that does not find it beside itself.
set(SCALEHP_IMGCODECS_BUILD_PATH "$<TARGET_FILE:scalehp_imgcodecs>" CACHE INTERNAL "")
target_compile_definitions(scalehp_engine PRIVATE SCALEHP_IMGCODECS_BUILD_PATH="${SCALEHP_IMGCODECS_BUILD_PATH}"
  SCALEHP_BUILD_DIR="${PROJECT_BINARY_DIR}"
  SCALEHP_INSTALL_LIBDIR="${CMAKE_INSTALL_LIBDIR}"
  SCALEHP_IMGCODECS_INSTALL_PATH="${CMAKE_INSTALL_FULL_LIBDIR}/scalehp/libscalehp_imgcodecs.so")
target_include_directories(scalehp_engine SYSTEM PUBLIC ${OpenCV_INCLUDE_DIRS})
target_compile_definitions(scalehp_engine PUBLIC SCALEHP_VERSION="${PROJECT_VERSION}"
                           SCALEHP_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
# Vulkan structs are initialized as `VkFooInfo x{VK_STRUCTURE_TYPE_FOO_INFO};`.
if(CMAKE_CXX_COMPILER_ID MATCHES "GNU|Clang")
  target_compile_options(scalehp_engine PRIVATE -Wno-missing-field-initializers)
  # GCC 12 reports false positives inside its own AVX-512 intrinsics (Eigen).
  if(CMAKE_CXX_COMPILER_ID STREQUAL "GNU")
    target_compile_options(scalehp_engine PUBLIC -Wno-maybe-uninitialized)
  endif()
endif()

# The engine as a library for applications: libscalehp.so, built from the same objects
# (compiled position-independent; -fno-semantic-interposition keeps GCC inlining across the
# engine's own functions as it does for the executables). Applications include
# <scalehp/scalehp.h> and link scalehp::scalehp, from an installed tree
# (find_package(scalehp)) or from add_subdirectory alike. The executables link the objects.
set_target_properties(scalehp_engine PROPERTIES POSITION_INDEPENDENT_CODE ON)
if(CMAKE_CXX_COMPILER_ID STREQUAL "GNU")
  target_compile_options(scalehp_engine PRIVATE -fno-semantic-interposition)
endif()
# <scalehp/NAME.h> in the build tree: a link to engine/, as include/scalehp is when installed.
set(SCALEHP_BUILD_INCLUDE ${PROJECT_BINARY_DIR}/include)
file(MAKE_DIRECTORY ${SCALEHP_BUILD_INCLUDE})
file(CREATE_LINK ${CMAKE_CURRENT_SOURCE_DIR} ${SCALEHP_BUILD_INCLUDE}/scalehp SYMBOLIC)

add_library(scalehp_shared SHARED $<TARGET_OBJECTS:scalehp_engine>)
add_library(scalehp::scalehp ALIAS scalehp_shared)
set_target_properties(scalehp_shared PROPERTIES OUTPUT_NAME scalehp EXPORT_NAME scalehp
                      VERSION ${PROJECT_VERSION} SOVERSION ${PROJECT_VERSION_MAJOR}.${PROJECT_VERSION_MINOR})
target_include_directories(scalehp_shared PUBLIC $<BUILD_INTERFACE:${SCALEHP_BUILD_INCLUDE}>
                           $<INSTALL_INTERFACE:${CMAKE_INSTALL_INCLUDEDIR}>)
# The public headers are C++17 (std::optional, std::to_chars): an application gets at least that.
target_compile_features(scalehp_shared PUBLIC cxx_std_17)
# The public headers include Vulkan, Eigen, nlohmann-json and (render.h) OpenCV's core.
target_link_libraries(scalehp_shared
  PUBLIC Vulkan::Vulkan Eigen3::Eigen nlohmann_json::nlohmann_json opencv_core
  PRIVATE opencv_imgproc JPEG::JPEG PNG::PNG Threads::Threads ${CMAKE_DL_LIBS} scalehp_shaders)

include(CMakePackageConfigHelpers)
file(GLOB SCALEHP_PUBLIC_HEADERS CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/*.h)
install(TARGETS scalehp_shared EXPORT scalehpTargets LIBRARY DESTINATION ${CMAKE_INSTALL_LIBDIR})
install(FILES ${SCALEHP_PUBLIC_HEADERS} DESTINATION ${CMAKE_INSTALL_INCLUDEDIR}/scalehp)
install(EXPORT scalehpTargets NAMESPACE scalehp:: DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/scalehp)
configure_package_config_file(${PROJECT_SOURCE_DIR}/cmake/scalehpConfig.cmake.in
                              ${PROJECT_BINARY_DIR}/scalehpConfig.cmake
                              INSTALL_DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/scalehp)
write_basic_package_version_file(${PROJECT_BINARY_DIR}/scalehpConfigVersion.cmake
                                 COMPATIBILITY SameMinorVersion)
install(FILES ${PROJECT_BINARY_DIR}/scalehpConfig.cmake ${PROJECT_BINARY_DIR}/scalehpConfigVersion.cmake
        DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/scalehp)
# pkg-config's scalehp.pc, relocatable: its prefix is found from the file's own folder
# (lib/pkgconfig, or lib/<arch>/pkgconfig under /usr).
string(REGEX REPLACE "[^/]+" ".." SCALEHP_PC_UP "${CMAKE_INSTALL_LIBDIR}/pkgconfig")
configure_file(${PROJECT_SOURCE_DIR}/cmake/scalehp.pc.in ${PROJECT_BINARY_DIR}/scalehp.pc @ONLY)
install(FILES ${PROJECT_BINARY_DIR}/scalehp.pc DESTINATION ${CMAKE_INSTALL_LIBDIR}/pkgconfig)

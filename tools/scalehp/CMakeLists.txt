# The `scalehp` command-line tool. Every cmd_*.cpp registers one subcommand with
# SCALEHP_COMMAND (see command.h); main.cpp dispatches.
file(GLOB SCALEHP_CLI_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/*.cpp)
add_executable(scalehp ${SCALEHP_CLI_SOURCES})
set_target_properties(scalehp PROPERTIES RUNTIME_OUTPUT_DIRECTORY ${PROJECT_BINARY_DIR})
target_link_libraries(scalehp PRIVATE scalehp_engine ${CMAKE_DL_LIBS})
# Video decoding is a module `scalehp infer` loads for a video file only
# (video/scalehp_video.h): linking libopencv_videoio into the tool cost every
# command ~60 ms of CPU at start, resolving FFmpeg's and GStreamer's libraries.
add_library(scalehp_video MODULE ${CMAKE_CURRENT_SOURCE_DIR}/video/scalehp_video.cpp)
set_target_properties(scalehp_video PROPERTIES LIBRARY_OUTPUT_DIRECTORY ${PROJECT_BINARY_DIR} PREFIX "lib")
target_include_directories(scalehp_video SYSTEM PRIVATE ${OpenCV_INCLUDE_DIRS})
target_link_libraries(scalehp_video PRIVATE opencv_videoio opencv_imgproc opencv_core)
add_dependencies(scalehp scalehp_video)
install(TARGETS scalehp_video LIBRARY DESTINATION lib/scalehp)
target_include_directories(scalehp PRIVATE ${CMAKE_CURRENT_SOURCE_DIR})
# The bundled default model and samples are found next to the sources when run
# from the build tree, and under share/scalehp when installed.
target_compile_definitions(scalehp PRIVATE SCALEHP_MODELS_DIR="${PROJECT_SOURCE_DIR}/models")
install(TARGETS scalehp RUNTIME DESTINATION bin)
install(DIRECTORY ${PROJECT_SOURCE_DIR}/models/ DESTINATION share/scalehp/models)

# The `scalehp` command-line tool. Every cmd_*.cpp registers one subcommand with
# SCALEHP_COMMAND (see command.h); main.cpp dispatches.
file(GLOB SCALEHP_CLI_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/*.cpp)
add_executable(scalehp ${SCALEHP_CLI_SOURCES})
set_target_properties(scalehp PROPERTIES RUNTIME_OUTPUT_DIRECTORY ${CMAKE_BINARY_DIR})
target_link_libraries(scalehp PRIVATE scalehp_engine)
target_include_directories(scalehp PRIVATE ${CMAKE_CURRENT_SOURCE_DIR})
# The bundled default model and samples are found next to the sources when run
# from the build tree, and under share/scalehp when installed.
target_compile_definitions(scalehp PRIVATE SCALEHP_MODELS_DIR="${CMAKE_SOURCE_DIR}/models")
install(TARGETS scalehp RUNTIME DESTINATION bin)
install(DIRECTORY ${CMAKE_SOURCE_DIR}/models/ DESTINATION share/scalehp/models)

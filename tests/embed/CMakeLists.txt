# An application that embeds the engine, as README's "Embedding the engine" shows: built
# against an installed tree (find_package) or, with -DSCALEHP_SOURCE=DIR, with the engine
# added as a subproject. tests/embed.sh builds and runs it.
cmake_minimum_required(VERSION 3.22)
project(scalehp_embed_example CXX)
# No CMAKE_CXX_STANDARD: scalehp::scalehp brings the C++17 its headers need.
if(SCALEHP_SOURCE)
  add_subdirectory(${SCALEHP_SOURCE} scalehp)
else()
  find_package(scalehp 0.1 REQUIRED)
endif()
add_executable(hands hands.cpp)
target_link_libraries(hands PRIVATE scalehp::scalehp)

# A renderer's project outside the tree: it finds the installed srdh client and links it.
cmake_minimum_required(VERSION 3.25)
project(srdh_consumer LANGUAGES CXX)
set(CMAKE_CXX_STANDARD 20)
find_package(srdh CONFIG REQUIRED)
add_executable(consumer main.cc)
target_link_libraries(consumer PRIVATE srdh::srdh_client)

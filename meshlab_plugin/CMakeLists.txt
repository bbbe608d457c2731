# shapespace MeshLab filter plugin (GPL-3.0-or-later, see LICENSE).
#
# Builds libfilter_shapespace.so against the libmeshlab-common.so of the
# MeshLab that will load it (the host), with MeshLab's and VCGlib's headers
# from a source tree at the matching commit, and Qt 5 headers and moc:
#
# * double precision, for pymeshlab: MESHLAB_LIB_DIR = pymeshlab/lib, which
#   also holds pymeshlab's private Qt 5.15.2 (linked instead of the system's);
# * single precision, for the MeshLab 2025.07 GUI: MESHLAB_LIB_DIR = the GUI's
#   own folder (build/src/distrib of a GUI built from source), whose
#   libmeshlab-common is linked with the system's Qt 5, so the plugin links
#   that Qt too, as MeshLab's own plugins do. Nothing of pymeshlab's.
#
# Normally run by `python -m shapespace_meshlab build`, which fills in the paths:
#
#   cmake -S meshlab_plugin -B build \
#     -DMESHLAB_LIB_DIR=.../site-packages/pymeshlab/lib \
#     -DMESHLAB_INCLUDE_DIR=.../meshlab/src   (holds common/) \
#     -DVCGLIB_DIR=.../vcglib
#   cmake --build build -j2
cmake_minimum_required(VERSION 3.16)
project(shapespace_meshlab_plugin LANGUAGES CXX)

set(MESHLAB_LIB_DIR "" CACHE PATH "the host's folder with libmeshlab-common.so (pymeshlab/lib, or a MeshLab GUI's)")
set(MESHLAB_INCLUDE_DIR "" CACHE PATH "MeshLab's src/ folder (holds common/), at the commit the host was built from")
set(VCGLIB_DIR "" CACHE PATH "VCGlib (holds vcg/ and wrap/), MeshLab's submodule at that commit")
set(MESHLAB_VERSION "2025.07d" CACHE STRING "MeshLab version the host reports (2025.07d: double precision)")
set(MESHLAB_SCALAR "double" CACHE STRING "MeshLab's Scalarm: double (pymeshlab, MeshLab2025.07d) or float")
option(SHAPESPACE_NO_UNDEFINED "link with --no-undefined (every symbol must be in the host's libraries)" ON)
option(SHAPESPACE_BUILD_LOADER_TEST "build the PluginManager loader test program" ON)

if(NOT MESHLAB_LIB_DIR OR NOT EXISTS "${MESHLAB_LIB_DIR}/libmeshlab-common.so")
  message(FATAL_ERROR "MESHLAB_LIB_DIR must hold libmeshlab-common.so (got '${MESHLAB_LIB_DIR}')")
endif()
if(NOT EXISTS "${MESHLAB_INCLUDE_DIR}/common/plugins/interfaces/filter_plugin.h")
  message(FATAL_ERROR "MESHLAB_INCLUDE_DIR must hold MeshLab's common/ headers (got '${MESHLAB_INCLUDE_DIR}')")
endif()
if(NOT EXISTS "${VCGLIB_DIR}/vcg/complex/complex.h")
  message(FATAL_ERROR "VCGLIB_DIR must hold VCGlib's vcg/ (got '${VCGLIB_DIR}')")
endif()

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_POSITION_INDEPENDENT_CODE ON)
set(CMAKE_AUTOMOC ON)

# Qt 5 headers and moc; the Qt libraries linked are the host's: those beside
# its libmeshlab-common when it ships its own (pymeshlab), else the system's.
find_package(Qt5 5.15 REQUIRED COMPONENTS Core Gui Widgets OpenGL Xml)
find_package(Eigen3 3.3 REQUIRED NO_MODULE)
find_path(GLEW_INCLUDE_DIR GL/glew.h REQUIRED)

set(QT_INCLUDES ${Qt5Core_INCLUDE_DIRS} ${Qt5Gui_INCLUDE_DIRS} ${Qt5Widgets_INCLUDE_DIRS}
                ${Qt5OpenGL_INCLUDE_DIRS} ${Qt5Xml_INCLUDE_DIRS})
if(EXISTS "${MESHLAB_LIB_DIR}/libQt5Core.so.5")
  set(HOST_QT "${MESHLAB_LIB_DIR}/libQt5Core.so.5" "${MESHLAB_LIB_DIR}/libQt5Gui.so.5"
              "${MESHLAB_LIB_DIR}/libQt5Widgets.so.5" "${MESHLAB_LIB_DIR}/libQt5OpenGL.so.5"
              "${MESHLAB_LIB_DIR}/libQt5Xml.so.5")
  message(STATUS "shapespace: linking the host's own Qt in ${MESHLAB_LIB_DIR}")
else()
  set(HOST_QT Qt5::Core Qt5::Gui Qt5::Widgets Qt5::OpenGL Qt5::Xml)
  message(STATUS "shapespace: linking the system's Qt ${Qt5Core_VERSION} (the host's)")
endif()
set(HOST_LIBS "${MESHLAB_LIB_DIR}/libmeshlab-common.so" ${HOST_QT})

function(shapespace_meshlab_target target)
  target_include_directories(${target} PRIVATE
    "${CMAKE_CURRENT_SOURCE_DIR}/src"
    "${MESHLAB_INCLUDE_DIR}"
    "${VCGLIB_DIR}"
    ${QT_INCLUDES} ${GLEW_INCLUDE_DIR})
  target_link_libraries(${target} PRIVATE Eigen3::Eigen)
  target_compile_definitions(${target} PRIVATE
    MESHLAB_VERSION=${MESHLAB_VERSION} MESHLAB_SCALAR=${MESHLAB_SCALAR}
    _GLIBCXX_USE_CXX11_ABI=1 QT_NO_DEBUG)
  # Qt 5 is built with -reduce-relocations: -fPIC everywhere, also for the executable
  target_compile_options(${target} PRIVATE -fPIC)
endfunction()

add_library(filter_shapespace MODULE
  src/filter_shapespace.cpp src/filter_shapespace.h
  src/ply_io.cpp src/ply_io.h src/textured_obj.cpp src/textured_obj.h)
shapespace_meshlab_target(filter_shapespace)
# DT_NEEDED on libmeshlab-common.so and Qt by soname: the host (pymeshlab or
# the GUI) has them loaded already, so no RPATH. --no-undefined proves that
# every symbol the plugin uses is in the host's libraries.
target_link_libraries(filter_shapespace PRIVATE ${HOST_LIBS})
if(SHAPESPACE_NO_UNDEFINED)
  target_link_options(filter_shapespace PRIVATE "-Wl,--no-undefined")
endif()
# MeshLab's loader looks for lib<name>.so
set_target_properties(filter_shapespace PROPERTIES PREFIX "lib" SUFFIX ".so" SKIP_BUILD_RPATH ON)

if(SHAPESPACE_BUILD_LOADER_TEST)
  # Loads a plugin folder with MeshLab's PluginManager, as the GUI does, and
  # runs the fit filter (tests/test_meshlab_plugin.py) or only checks that the
  # plugin loads (--check, before install-gui copies it). Linked like the
  # host: its libmeshlab-common (found by RPATH) and the same Qt.
  add_executable(shapespace_plugin_loader_test tests/plugin_loader_test.cpp src/ply_io.cpp src/ply_io.h)
  shapespace_meshlab_target(shapespace_plugin_loader_test)
  target_link_libraries(shapespace_plugin_loader_test PRIVATE ${HOST_LIBS})
  set_target_properties(shapespace_plugin_loader_test PROPERTIES
    BUILD_RPATH "${MESHLAB_LIB_DIR}" INSTALL_RPATH "${MESHLAB_LIB_DIR}")
  target_link_options(shapespace_plugin_loader_test PRIVATE "-Wl,--disable-new-dtags")
endif()

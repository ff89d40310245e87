# Passed as -DCMAKE_PROJECT_INCLUDE: PyPI's ROS wheels export their *__rosidl_generator_py targets with the
# Python and numpy include folders of the machine that built the wheels (/opt/python/...), which do not exist
# here. Once the package's find_package calls have imported them, point them at this interpreter's.
function(occmae_fix_python_includes)
  execute_process(
    COMMAND "${Python3_EXECUTABLE}" -c "import sysconfig, numpy; print(sysconfig.get_paths()['include']); print(numpy.get_include())"
    OUTPUT_VARIABLE here OUTPUT_STRIP_TRAILING_WHITESPACE COMMAND_ERROR_IS_FATAL ANY)
  string(REPLACE "\n" ";" here "${here}")
  get_property(targets DIRECTORY "${CMAKE_SOURCE_DIR}" PROPERTY IMPORTED_TARGETS)
  foreach(target IN LISTS targets)
    if(target MATCHES "__rosidl_generator_py$")
      get_target_property(dirs ${target} INTERFACE_INCLUDE_DIRECTORIES)
      if(NOT dirs)
        set(dirs "")
      endif()
      list(FILTER dirs EXCLUDE REGEX "^/opt/python/")
      list(APPEND dirs ${here})
      list(REMOVE_DUPLICATES dirs)
      set_target_properties(${target} PROPERTIES INTERFACE_INCLUDE_DIRECTORIES "${dirs}")
    endif()
  endforeach()
endfunction()
cmake_language(DEFER DIRECTORY "${CMAKE_SOURCE_DIR}" CALL occmae_fix_python_includes)

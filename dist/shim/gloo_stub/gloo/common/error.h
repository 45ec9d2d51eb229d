// Stand-in for gloo/common/error.h (see ../../README.md): ProcessGroupGloo.hpp includes it but
// uses nothing from it.
#pragma once

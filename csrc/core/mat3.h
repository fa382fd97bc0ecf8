// Hand-written 3x3 products over Eigen's fixed-size storage.
//
// Why not Eigen's operator*: at the project's -O2 build flags gcc 12 does not flatten Eigen's
// product expression templates, and the 3x3 products ran about 5x slower than these loops
// (measured; see docs/cpu.md). Element access inlines fine, so Eigen stays the storage type.
#pragma once

#include "macros.h"

namespace procrustes {
namespace core {

// A B
PROCRUSTES_HD Mat3 mul(const Mat3& A, const Mat3& B) {
  Mat3 C;
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) C(i, j) = A(i, 0) * B(0, j) + A(i, 1) * B(1, j) + A(i, 2) * B(2, j);
  return C;
}

// A^T B
PROCRUSTES_HD Mat3 mul_tn(const Mat3& A, const Mat3& B) {
  Mat3 C;
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) C(i, j) = A(0, i) * B(0, j) + A(1, i) * B(1, j) + A(2, i) * B(2, j);
  return C;
}

// A B^T
PROCRUSTES_HD Mat3 mul_nt(const Mat3& A, const Mat3& B) {
  Mat3 C;
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) C(i, j) = A(i, 0) * B(j, 0) + A(i, 1) * B(j, 1) + A(i, 2) * B(j, 2);
  return C;
}

// A v
PROCRUSTES_HD Vec3 mul(const Mat3& A, const Vec3& v) {
  return Vec3(A(0, 0) * v(0) + A(0, 1) * v(1) + A(0, 2) * v(2), A(1, 0) * v(0) + A(1, 1) * v(1) + A(1, 2) * v(2),
              A(2, 0) * v(0) + A(2, 1) * v(1) + A(2, 2) * v(2));
}

// A^T v
PROCRUSTES_HD Vec3 mul_t(const Mat3& A, const Vec3& v) {
  return Vec3(A(0, 0) * v(0) + A(1, 0) * v(1) + A(2, 0) * v(2), A(0, 1) * v(0) + A(1, 1) * v(1) + A(2, 1) * v(2),
              A(0, 2) * v(0) + A(1, 2) * v(1) + A(2, 2) * v(2));
}

PROCRUSTES_HD double dot3(const Vec3& a, const Vec3& b) { return a(0) * b(0) + a(1) * b(1) + a(2) * b(2); }

PROCRUSTES_HD Vec3 cross3(const Vec3& a, const Vec3& b) {
  return Vec3(a(1) * b(2) - a(2) * b(1), a(2) * b(0) - a(0) * b(2), a(0) * b(1) - a(1) * b(0));
}

PROCRUSTES_HD double det3(const Mat3& A) {
  return A(0, 0) * (A(1, 1) * A(2, 2) - A(1, 2) * A(2, 1)) - A(0, 1) * (A(1, 0) * A(2, 2) - A(1, 2) * A(2, 0)) +
         A(0, 2) * (A(1, 0) * A(2, 1) - A(1, 1) * A(2, 0));
}

PROCRUSTES_HD Vec3 column(const Mat3& A, int j) { return Vec3(A(0, j), A(1, j), A(2, j)); }

PROCRUSTES_HD void set_column(Mat3& A, int j, const Vec3& v) {
  A(0, j) = v(0);
  A(1, j) = v(1);
  A(2, j) = v(2);
}

}  // namespace core
}  // namespace procrustes

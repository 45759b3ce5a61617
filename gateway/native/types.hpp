// The Eigen types of gateway._native's C++ core and the shape checks its entry points make; no
// Python module of its own (on the Python side these are the numpy float64 arrays the gateway
// hands over). Part of the Python-free core: nothing under gateway/native/*.hpp includes nanobind
// or Python.h; gateway/native/bindings.cpp alone does.
#pragma once

#include <Eigen/Core>

#include <stdexcept>
#include <string>

namespace elastic_hil::gateway {

using Eigen::Index;
using Mat = Eigen::MatrixXd;
using Vec = Eigen::VectorXd;
using RowMat = Eigen::Matrix<double, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
using CMap = Eigen::Map<const Vec>;

constexpr int kMaxJoints = 16;  // the most joints the cycle (observer, controllers, fused) takes

// n numbers, or std::invalid_argument naming what (a ValueError in Python)
inline void need(Index size, Index n, const char* what) {
  if (size != n)
    throw std::invalid_argument(std::string(what) + ": expected " + std::to_string(n) + " numbers, got " +
                                std::to_string(size));
}

template <typename Derived>
void need(const Eigen::DenseBase<Derived>& v, Index n, const char* what) {
  need(v.size(), n, what);
}

// a rows x cols matrix, or std::invalid_argument naming what
inline void need(const Mat& a, Index rows, Index cols, const char* what) {
  if (a.rows() != rows || a.cols() != cols)
    throw std::invalid_argument(std::string(what) + ": expected a " + std::to_string(rows) + " x " +
                                std::to_string(cols) + " matrix, got " + std::to_string(a.rows()) + " x " +
                                std::to_string(a.cols()));
}

}  // namespace elastic_hil::gateway

// vcm_tool: Voronoi covariance measures of a point cloud by CGAL::compute_vcm.
//
//   vcm_tool IN.bin OUT.bin R r [THRESHOLD FLAGS.bin]
//
// IN.bin: n*3 little-endian float64 (x y z per point). OUT.bin: n*6 float64, the covariance
// upper triangles in CGAL's layout (xx xy xz yy yz zz). With THRESHOLD, FLAGS.bin gets one byte
// per point: CGAL::vcm_is_on_feature_edge(cov, THRESHOLD). R is the offset radius, r the
// convolution radius (CGAL's names). Exit 0 on success, 1 on bad input, 2 on I/O errors.
#include <CGAL/Exact_predicates_inexact_constructions_kernel.h>
#include <CGAL/vcm_estimate_edges.h>

#include <array>
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <vector>

typedef CGAL::Exact_predicates_inexact_constructions_kernel Kernel;
typedef Kernel::Point_3 Point;
typedef std::array<double, 6> Covariance;

int main(int argc, char** argv) {
  if (argc != 5 && argc != 7) {
    std::fprintf(stderr, "usage: %s IN.bin OUT.bin R r [THRESHOLD FLAGS.bin]\n", argv[0]);
    return 1;
  }
  const double offset_radius = std::atof(argv[3]);
  const double convolution_radius = std::atof(argv[4]);
  if (!(offset_radius > 0) || !(convolution_radius > 0)) {
    std::fprintf(stderr, "radii must be positive\n");
    return 1;
  }
  std::ifstream in(argv[1], std::ios::binary | std::ios::ate);
  if (!in) { std::fprintf(stderr, "cannot read %s\n", argv[1]); return 2; }
  const std::streamsize bytes = in.tellg();
  if (bytes <= 0 || bytes % (3 * sizeof(double)) != 0) {
    std::fprintf(stderr, "%s: size is not a multiple of 24 bytes\n", argv[1]);
    return 1;
  }
  const std::size_t n = static_cast<std::size_t>(bytes) / (3 * sizeof(double));
  std::vector<double> xyz(3 * n);
  in.seekg(0);
  in.read(reinterpret_cast<char*>(xyz.data()), bytes);
  std::vector<Point> points;
  points.reserve(n);
  for (std::size_t i = 0; i < n; ++i) points.emplace_back(xyz[3 * i], xyz[3 * i + 1], xyz[3 * i + 2]);

  std::vector<Covariance> cov;
  CGAL::compute_vcm(points, cov, offset_radius, convolution_radius,
                    CGAL::parameters::geom_traits(Kernel()));

  std::ofstream out(argv[2], std::ios::binary);
  for (const Covariance& c : cov) out.write(reinterpret_cast<const char*>(c.data()), sizeof(c));
  if (!out) { std::fprintf(stderr, "cannot write %s\n", argv[2]); return 2; }
  if (argc == 7) {
    const double threshold = std::atof(argv[5]);
    std::ofstream flags(argv[6], std::ios::binary);
    for (Covariance& c : cov) {
      const char on = CGAL::vcm_is_on_feature_edge(c, threshold) ? 1 : 0;
      flags.write(&on, 1);
    }
    if (!flags) { std::fprintf(stderr, "cannot write %s\n", argv[6]); return 2; }
  }
  return 0;
}

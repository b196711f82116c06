//! Mesh validation: each bad input is refused with a message naming the problem.

use viscera_core::mesh::TetMesh;
use viscera_core::Error;

fn unit_tet() -> Vec<[f64; 3]> {
    vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
}

#[test]
fn box_grid_has_expected_counts_volume_and_boundary() {
    let m = TetMesh::box_grid([3, 2, 4], [0.3, 0.2, 0.4]).unwrap();
    assert_eq!(m.n_nodes(), 4 * 3 * 5);
    assert_eq!(m.n_tets(), 6 * 24);
    assert!((m.volume() - 0.3 * 0.2 * 0.4).abs() < 1e-15);
    // Boundary: 2 triangles per boundary square, outward normals sum to zero (closed surface).
    let faces = m.boundary_faces();
    assert_eq!(faces.len(), 2 * 2 * (3 * 2 + 2 * 4 + 3 * 4));
    let p = m.points();
    let mut sum = [0.0; 3];
    let mut outward = 0.0;
    for f in &faces {
        let (a, b, c) = (p[f[0]], p[f[1]], p[f[2]]);
        let u = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
        let v = [c[0] - a[0], c[1] - a[1], c[2] - a[2]];
        let n = [
            u[1] * v[2] - u[2] * v[1],
            u[2] * v[0] - u[0] * v[2],
            u[0] * v[1] - u[1] * v[0],
        ];
        let centroid: Vec<f64> = (0..3).map(|i| (a[i] + b[i] + c[i]) / 3.0).collect();
        // Divergence theorem: sum of x . n dA / 3 over the surface is the volume.
        outward += (0..3).map(|i| centroid[i] * n[i] / 2.0).sum::<f64>() / 3.0;
        for i in 0..3 {
            sum[i] += n[i];
        }
    }
    assert!(sum.iter().all(|s| s.abs() < 1e-12));
    assert!(
        (outward - m.volume()).abs() < 1e-12,
        "boundary faces are not outward: {outward}"
    );
}

#[test]
fn inverted_elements_are_reported_with_indices() {
    let mut p = unit_tet();
    p.push([1.0, 1.0, 1.0]);
    let err = TetMesh::new(p, vec![[0, 1, 2, 3], [1, 2, 3, 4], [1, 3, 2, 4]]).unwrap_err();
    match &err {
        Error::BadElements { kind, elements, .. } => {
            assert_eq!(*kind, "inverted");
            assert_eq!(elements, &vec![2]);
        }
        other => panic!("unexpected error {other:?}"),
    }
    assert!(err.to_string().contains("swap two nodes"));
}

#[test]
fn degenerate_nan_out_of_range_and_unreferenced_are_refused() {
    let flat = vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 0.0]];
    assert!(matches!(
        TetMesh::new(flat, vec![[0, 1, 2, 3]]),
        Err(Error::BadElements { kind: "degenerate", .. })
    ));
    let mut nan = unit_tet();
    nan[2][1] = f64::NAN;
    let e = TetMesh::new(nan, vec![[0, 1, 2, 3]]).unwrap_err().to_string();
    assert!(e.contains("node 2") && e.contains("non-finite"), "{e}");
    let e = TetMesh::new(unit_tet(), vec![[0, 1, 2, 7]]).unwrap_err().to_string();
    assert!(e.contains("node 7") && e.contains("only 4 nodes"), "{e}");
    let mut extra = unit_tet();
    extra.push([5.0, 5.0, 5.0]);
    let e = TetMesh::new(extra, vec![[0, 1, 2, 3]]).unwrap_err().to_string();
    assert!(e.contains("belong to no tetrahedron") && e.contains("[4]"), "{e}");
    let e = TetMesh::new(unit_tet(), vec![[0, 1, 1, 3]]).unwrap_err().to_string();
    assert!(e.contains("repeats node 1"), "{e}");
}

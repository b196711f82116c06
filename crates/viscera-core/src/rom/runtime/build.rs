//! Construction of a [`ReducedRuntime`]: validation of the offline arrays (each error names the
//! array and the fix) and the precomputed surface rows, topology and default contact stiffness.

use super::*;

fn invalid(msg: String) -> Error {
    Error::ReducedModel(msg)
}

impl ReducedRuntime {
    /// Validates the arrays and precomputes the surface rows of the basis, the reference surface
    /// and its contact topology, and the default contact stiffness.
    ///
    /// Errors ([`Error::ReducedModel`]) name the offending array: wrong lengths, non-finite values,
    /// indices out of range or repeated, a stiffness that is not symmetric positive definite, basis
    /// rows at fixed dofs that are not zero, negative creep amplitudes or non-positive time
    /// constants, or a surface that cannot move at all.
    pub fn new(data: ReducedModelData) -> Result<Self> {
        Self::build(data, None)
    }

    /// The hyper-reduced nonlinear viscoelastic runtime ([`HyperOperator`]): the internal force of
    /// `model` (material, Prony series, element; the mesh the basis lives on) projected on
    /// `data.basis` and integrated over the sampled entities of `hyper`. `data.stiffness` is
    /// ignored (pass it empty: the runtime uses the operator's tangent at rest for the default
    /// contact stiffness) and `data.creep_terms` must be empty (creep comes from the Prony series).
    ///
    /// Errors ([`Error::ReducedModel`]): as [`Self::new`], points that are not the model's nodes,
    /// creep terms given, an invalid hyper-reduction ([`HyperOperator::new`]), or a tangent at rest
    /// that is not positive definite (too few sampled entities to hold the basis).
    pub fn hyper(model: &Model, data: ReducedModelData, hyper: &HyperReduction) -> Result<Self> {
        Self::build(data, Some((model, hyper)))
    }

    fn build(data: ReducedModelData, hyper: Option<(&Model, &HyperReduction)>) -> Result<Self> {
        let ReducedModelData {
            basis,
            n_modes: r,
            stiffness: k_r,
            points,
            surface_nodes,
            surface_triangles,
            creep_terms,
            n_creep_terms: n_creep,
            fixed,
        } = data;
        let n = points.len();
        if n == 0 {
            return Err(invalid(
                "points is empty: pass the (n, 3) reference node positions in metres".into(),
            ));
        }
        if let Some(a) = points.iter().position(|p| p.iter().any(|v| !v.is_finite())) {
            return Err(invalid(format!("points row {a} is not finite: {:?}", points[a])));
        }
        if r == 0 {
            return Err(invalid(
                "the basis has no modes: pass a (3n, r) basis with r >= 1".into(),
            ));
        }
        if basis.len() != 3 * n * r {
            return Err(invalid(format!(
                "basis has {} entries, expected 3n x r = {} x {r} for n = {n} points",
                basis.len(),
                3 * n
            )));
        }
        if let Some(i) = basis.iter().position(|v| !v.is_finite()) {
            return Err(invalid(format!("basis entry ({}, {}) is not finite", i / r, i % r)));
        }
        let hyper_operator = match hyper {
            Some((model, h)) => {
                if model.mesh.n_nodes() != n || model.mesh.points().iter().zip(&points).any(|(a, b)| a != b) {
                    return Err(invalid(format!(
                        "points ({n} nodes) are not the reference nodes of the model ({} nodes): build the \
                         hyper-reduced runtime with the model the basis was computed on",
                        model.mesh.n_nodes()
                    )));
                }
                if n_creep != 0 || !creep_terms.is_empty() {
                    return Err(invalid(
                        "creep terms were given to a hyper-reduced runtime, whose creep comes from the model's \
                         Prony series: pass no creep terms"
                            .into(),
                    ));
                }
                Some(HyperOperator::new(model, &basis, r, h)?)
            }
            None => None,
        };
        // The hyper-reduced operator's tangent at rest stands for K_r (default contact stiffness,
        // and its positive definiteness is the check that the sampling holds the basis).
        let k_r = match &hyper_operator {
            Some(op) => {
                let mut st = op.new_state();
                let mut f = vec![0.0; r];
                let mut k = vec![0.0; r * r];
                op.force_and_tangent(&mut st, &vec![0.0; r], &mut f, Some(&mut k))?;
                k
            }
            None => k_r,
        };
        if k_r.len() != r * r {
            return Err(invalid(format!(
                "reduced stiffness has {} entries, expected r x r = {r} x {r} to match the basis",
                k_r.len()
            )));
        }
        if k_r.iter().any(|v| !v.is_finite()) {
            return Err(invalid("reduced stiffness contains NaN or infinite values".into()));
        }
        let kmax = k_r.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        for i in 0..r {
            for j in 0..i {
                let (a, b) = (k_r[i * r + j], k_r[j * r + i]);
                if (a - b).abs() > 1e-8 * kmax {
                    return Err(invalid(format!(
                        "reduced stiffness is not symmetric: K[{i},{j}] = {a:e} but K[{j},{i}] = {b:e}; \
                         use B^T K B with a symmetric K (or (K + K^T)/2)"
                    )));
                }
            }
        }
        let mut chol = k_r.clone();
        if !cholesky(&mut chol, r) {
            return Err(invalid(
                "reduced stiffness is not positive definite: check that the basis columns are linearly \
                 independent and that the full stiffness has the boundary conditions applied (for a \
                 hyper-reduced model: that the sampled elements hold every mode, i.e. lower the ECSW \
                 tolerance)"
                    .into(),
            ));
        }
        for &a in &fixed {
            if a >= n {
                return Err(invalid(format!("fixed node {a} is out of range (n = {n} points)")));
            }
        }
        let bmax = basis.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        for &a in &fixed {
            let rows = &basis[3 * a * r..3 * (a + 1) * r];
            let worst = rows.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            if worst > 1e-9 * bmax {
                return Err(invalid(format!(
                    "basis rows of fixed node {a} are not zero (max |B| = {worst:e} there, {bmax:e} overall): \
                     zero the rows of fixed dofs so the modes satisfy the boundary conditions, or do not list \
                     node {a} as fixed"
                )));
            }
        }
        let s = surface_nodes.len();
        if s == 0 {
            return Err(invalid(
                "surface_nodes is empty: the probe needs surface nodes to touch".into(),
            ));
        }
        let mut local = vec![usize::MAX; n];
        for (i, &a) in surface_nodes.iter().enumerate() {
            if a >= n {
                return Err(invalid(format!(
                    "surface node {a} (entry {i}) is out of range (n = {n} points)"
                )));
            }
            if local[a] != usize::MAX {
                return Err(invalid(format!(
                    "surface node {a} is listed twice (entries {} and {i})",
                    local[a]
                )));
            }
            local[a] = i;
        }
        let mut triangles = Vec::with_capacity(surface_triangles.len());
        for (t, tri) in surface_triangles.iter().enumerate() {
            let mut out = [0usize; 3];
            for (o, &a) in out.iter_mut().zip(tri) {
                if a >= n || local[a] == usize::MAX {
                    return Err(invalid(format!(
                        "surface triangle {t} uses node {a}, which is not in surface_nodes; triangles index \
                         nodes of the full mesh and all their nodes must be surface nodes"
                    )));
                }
                *o = local[a];
            }
            if out[0] == out[1] || out[1] == out[2] || out[0] == out[2] {
                return Err(invalid(format!("surface triangle {t} repeats a node: {tri:?}")));
            }
            triangles.push(out);
        }
        if creep_terms.len() != s * n_creep * 2 {
            return Err(invalid(format!(
                "creep_terms has {} entries, expected s x K x 2 = {s} x {n_creep} x 2 (one (a_k, theta_k) pair \
                 per surface node and term)",
                creep_terms.len()
            )));
        }
        for i in 0..s {
            for k in 0..n_creep {
                let (a, th) = (
                    creep_terms[2 * (i * n_creep + k)],
                    creep_terms[2 * (i * n_creep + k) + 1],
                );
                if !(a.is_finite() && a >= 0.0) {
                    return Err(invalid(format!(
                        "creep amplitude a_{k} = {a} of surface entry {i} must be finite and >= 0 (creep ratio \
                         1 + sum a_k (1 - exp(-t/theta_k)) can only grow)"
                    )));
                }
                if !(th.is_finite() && th > 0.0) {
                    return Err(invalid(format!(
                        "creep time constant theta_{k} = {th} of surface entry {i} must be a positive time in seconds"
                    )));
                }
            }
        }

        let mut basis_s = Vec::with_capacity(3 * s * r);
        let mut reference = Vec::with_capacity(3 * s);
        for &a in &surface_nodes {
            basis_s.extend_from_slice(&basis[3 * a * r..3 * (a + 1) * r]);
            reference.extend_from_slice(&points[a]);
        }
        if triangles.is_empty() {
            return Err(invalid(
                "surface_triangles is empty: the probe touches the surface triangles; pass the (k, 3) outward \
                 boundary triangles of the mesh"
                    .into(),
            ));
        }
        // The contact surface: the triangles not all of whose nodes are fixed (contact::touchable_triangles).
        let mut fixed_local = vec![false; s];
        for &a in &fixed {
            if local[a] != usize::MAX {
                fixed_local[local[a]] = true;
            }
        }
        let touchable = contact::touchable_triangles(&triangles, |i| fixed_local[i]);
        if touchable.is_empty() {
            return Err(invalid(
                "every surface triangle has all its nodes fixed: the probe could never deform the model; pass the \
                 free boundary triangles"
                    .into(),
            ));
        }
        let topology = SurfaceTopology::new(s, &touchable).with_reference(&reference);
        let bbox = bounding_box(&points.iter().flatten().copied().collect::<Vec<f64>>());
        let default_stiffness = point_stiffness_median(&basis_s, &chol, r, s).ok_or_else(|| {
            invalid(
                "no surface node moves in any mode (all surface rows of the basis are zero): the probe \
                     could never deform the model"
                    .into(),
            )
        })? * DEFAULT_STIFFNESS_FACTOR;
        // B stored once: the surface rows column-major, the interior rows row-major.
        let mut basis_t = vec![0.0; 3 * s * r];
        for (dof, row) in basis_s.chunks_exact(r).enumerate() {
            for (q, &b) in row.iter().enumerate() {
                basis_t[q * 3 * s + dof] = b;
            }
        }
        drop(basis_s);
        let mut node_slot = local;
        let mut interior = Vec::with_capacity(3 * (n - s) * r);
        for (a, slot) in node_slot.iter_mut().enumerate() {
            if *slot == usize::MAX {
                *slot = s + interior.len() / (3 * r);
                interior.extend_from_slice(&basis[3 * a * r..3 * (a + 1) * r]);
            }
        }
        drop(basis);
        let operator = match hyper_operator {
            Some(op) => Operator::Hyper(op),
            None => Operator::Linear(LinearOperator::new(r, k_r.clone(), creep_terms, n_creep, s)),
        };
        Ok(Self {
            id: NEXT_ID.fetch_add(1, Ordering::Relaxed),
            n_nodes: n,
            r,
            n_creep,
            basis_t,
            interior,
            node_slot,
            k_r,
            operator,
            coverage: None,
            surface_nodes,
            triangles,
            reference,
            topology,
            bbox,
            xi_floor: 1e-3 * ((0..3).map(|k| (bbox.1[k] - bbox.0[k]).powi(2)).sum::<f64>()).sqrt(),
            default_stiffness,
            max_iterations: 12,
            rtol: 1e-10,
        })
    }
}

/// Median over surface nodes that move of k_i = 1 / max_d (B_i K_r^{-1} B_i^T)_dd; None if no
/// surface node moves.
fn point_stiffness_median(basis_s: &[f64], chol: &[f64], r: usize, s: usize) -> Option<f64> {
    let mut y = vec![0.0; r];
    let mut k = Vec::with_capacity(s);
    for i in 0..s {
        let mut worst = 0.0f64;
        for d in 0..3 {
            let row = &basis_s[(3 * i + d) * r..(3 * i + d + 1) * r];
            y.copy_from_slice(row);
            cholesky_solve(chol, r, &mut y);
            worst = worst.max(dot(row, &y));
        }
        if worst > 0.0 {
            k.push(1.0 / worst);
        }
    }
    if k.is_empty() {
        return None;
    }
    k.sort_by(f64::total_cmp);
    Some(k[k.len() / 2])
}

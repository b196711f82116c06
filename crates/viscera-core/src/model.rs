//! The immutable model: mesh, material, element formulation, viscoelasticity, boundary
//! conditions and loads, plus everything derived from them once (element geometry, sparsity
//! pattern, colouring, load vectors).

use std::sync::Arc;

use crate::assembly::colouring::colour;
use crate::assembly::pattern::{FreePattern, Pattern};
use crate::element::tet4::Tet4Geometry;
use crate::element::ElementKind;
use crate::error::{Error, Result};
use crate::loads::{Dirichlet, Load};
use crate::material::Hyperelastic;
use crate::mesh::tet_mesh::{cross, sub};
use crate::mesh::TetMesh;
use crate::viscous::Prony;

/// Node-patch data of the average-nodal-pressure element (only built for `Tet4Anp`).
#[derive(Debug, Clone)]
pub(crate) struct AnpData {
    /// Reference nodal volume V_a = sum_{e∋a} V_e / 4 [m^3].
    pub vol0: Vec<f64>,
    /// Elements around each node (CSR).
    pub elem_ptr: Vec<usize>,
    pub elems: Vec<usize>,
    /// Patch nodes of each node (CSR, sorted): the nodes of the elements around it.
    pub patch_ptr: Vec<usize>,
    pub patch: Vec<usize>,
    /// For node a, the block bases of every (row, column) pair of its patch, row-major:
    /// pair_base[pair_ptr[a] + r * p + c] with p = patch size.
    pub pair_ptr: Vec<usize>,
    pub pair_base: Vec<usize>,
    /// Node colours: nodes of one colour have disjoint patches.
    pub node_colours: Vec<Vec<usize>>,
    /// For the k-th element around node a (`elems[elem_ptr[a] + k]`), the patch slot of each of
    /// its four nodes in a's patch: elem_slot[elem_ptr[a] + k][ln] (so the patch pass needs no
    /// search).
    pub elem_slot: Vec<[u32; 4]>,
    /// The element part's own pattern (the tet4 1-ring: node pairs of a common element), on
    /// which the solver form (`assembly::global::evaluate_split`) writes K_e: the augmented
    /// solve needs no more, and it is about a quarter of the 2-ring model pattern.
    pub elem_pattern: Pattern,
    /// Per element, the block bases of its 16 node pairs in `elem_pattern` (as
    /// [`Model::elem_base`] in the model pattern).
    pub elem_base: Vec<[usize; 16]>,
    /// Index in the model pattern of every entry of `elem_pattern` (to form the condensed
    /// tangent from a solver-form evaluation).
    pub elem_to_model: Vec<usize>,
}

/// The finite-element model (immutable once built). Build it with [`Model::builder`].
#[derive(Debug, Clone)]
pub struct Model {
    pub(crate) mesh: TetMesh,
    pub(crate) material: Arc<dyn Hyperelastic>,
    pub(crate) element: ElementKind,
    pub(crate) prony: Option<Prony>,
    pub(crate) density: f64,
    pub(crate) dirichlet: Vec<Dirichlet>,
    pub(crate) loads: Vec<Load>,
    pub(crate) geometry: Vec<Tet4Geometry>,
    pub(crate) pattern: Pattern,
    /// Per element, block bases of its 16 node pairs (row a, column b) -> index 4a + b.
    pub(crate) elem_base: Vec<[usize; 16]>,
    /// Parallel assembly: part p owns the nodes part_nodes[p]..part_nodes[p + 1] and lists, in
    /// increasing order, every element touching one of them (see `assembly::global`).
    pub(crate) part_nodes: Vec<usize>,
    pub(crate) elem_parts: Vec<Vec<usize>>,
    /// The elements of each part in batches of four, geometry in lanes (`assembly::batch`).
    pub(crate) batches: Vec<Vec<crate::assembly::batch::ElementBatch>>,
    pub(crate) anp: Option<AnpData>,
    pub(crate) constrained: Vec<bool>,
    pub(crate) free: FreePattern,
    /// Load vectors (3N) before their time functions, one per load.
    pub(crate) load_vectors: Vec<Vec<f64>>,
    /// Unique per build (clones share it): lets a solver or state tell its model apart from
    /// another of the same size.
    pub(crate) id: u64,
}

static NEXT_MODEL_ID: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(1);

/// Builder for [`Model`]; `build` validates everything.
#[derive(Debug, Clone)]
pub struct ModelBuilder {
    mesh: TetMesh,
    material: Arc<dyn Hyperelastic>,
    element: Option<ElementKind>,
    prony: Option<Prony>,
    density: f64,
    dirichlet: Vec<Dirichlet>,
    loads: Vec<Load>,
}

impl ModelBuilder {
    /// Element formulation; default: T4ANP for nearly incompressible materials, else T4.
    pub fn element(mut self, kind: ElementKind) -> Self {
        self.element = Some(kind);
        self
    }
    /// Quasi-linear viscoelasticity with this Prony series (default: none, purely elastic).
    pub fn viscoelastic(mut self, prony: Prony) -> Self {
        self.prony = if prony.is_empty() { None } else { Some(prony) };
        self
    }
    /// Mass density [kg/m^3] used by dynamics (default 1000, roughly soft tissue).
    pub fn density(mut self, rho: f64) -> Self {
        self.density = rho;
        self
    }
    /// Adds a displacement constraint.
    pub fn dirichlet(mut self, bc: Dirichlet) -> Self {
        self.dirichlet.push(bc);
        self
    }
    /// Fixes all directions of `nodes`.
    pub fn fix(self, nodes: Vec<usize>) -> Self {
        self.dirichlet(Dirichlet::fixed(nodes))
    }
    /// Adds a load.
    pub fn load(mut self, load: Load) -> Self {
        self.loads.push(load);
        self
    }

    /// Validates the inputs and precomputes patterns, colouring and load vectors.
    pub fn build(self) -> Result<Model> {
        let ModelBuilder {
            mesh,
            material,
            element,
            prony,
            density,
            dirichlet,
            loads,
        } = self;
        if !(density.is_finite() && density > 0.0) {
            return Err(Error::Material(format!(
                "density {density} kg/m^3 must be positive and finite"
            )));
        }
        let n = mesh.n_nodes();
        let element = element.unwrap_or_else(|| ElementKind::default_for(material.nearly_incompressible()));

        // Boundary conditions.
        let mut constrained = vec![false; 3 * n];
        let mut owner: Vec<Option<usize>> = vec![None; 3 * n];
        for (k, bc) in dirichlet.iter().enumerate() {
            bc.time.validate()?;
            if bc.nodes.is_empty() {
                return Err(Error::BoundaryCondition(format!(
                    "displacement constraint {k} has no nodes"
                )));
            }
            if let Some(&a) = bc.nodes.iter().find(|&&a| a >= n) {
                return Err(Error::BoundaryCondition(format!(
                    "displacement constraint {k} names node {a}, but the mesh has {n} nodes"
                )));
            }
            if bc.value.iter().any(|v| !v.is_finite()) {
                return Err(Error::BoundaryCondition(format!(
                    "displacement constraint {k} has a non-finite value"
                )));
            }
            for &a in &bc.nodes {
                for i in 0..3 {
                    if !bc.dofs[i] {
                        continue;
                    }
                    let d = 3 * a + i;
                    // Two constraints on one dof must prescribe the same u_i(t); otherwise the last
                    // would silently win (identical duplicates are harmless and kept).
                    match owner[d] {
                        Some(j) if !same_prescription(&dirichlet[j], bc, i) => {
                            return Err(Error::BoundaryCondition(format!(
                                "displacement constraints {j} and {k} both prescribe direction {} of node {a} with \
                                 different values ({} m and {} m, time functions {:?} and {:?}); remove the node from \
                                 one of them",
                                ["x", "y", "z"][i],
                                dirichlet[j].value[i],
                                bc.value[i],
                                dirichlet[j].time,
                                bc.time
                            )));
                        }
                        Some(_) => {}
                        None => owner[d] = Some(k),
                    }
                    constrained[d] = true;
                }
            }
        }
        let n_fixed = constrained.iter().filter(|&&c| c).count();
        if n_fixed < 6 {
            return Err(Error::Singular(format!(
                "only {n_fixed} displacement component(s) are constrained, so rigid-body motion is free and the \
                 static stiffness is singular; fix at least three non-collinear nodes (e.g. one end of the organ)"
            )));
        }

        let geometry: Vec<Tet4Geometry> = (0..mesh.n_tets())
            .map(|e| Tet4Geometry::new(&mesh.element_points(e)))
            .collect();

        // Node-to-element adjacency.
        let (elem_ptr, elems) = node_elements(&mesh);
        let (patch_ptr, patch) = node_patches(&mesh, &elem_ptr, &elems);

        // Sparsity: 1-ring for T4; for T4ANP nodes coupled through a common patch (2-ring).
        let ring1 = || -> Vec<Vec<usize>> { (0..n).map(|c| patch[patch_ptr[c]..patch_ptr[c + 1]].to_vec()).collect() };
        let adjacency: Vec<Vec<usize>> = match element {
            ElementKind::Tet4 => ring1(),
            ElementKind::Tet4Anp => (0..n)
                .map(|c| {
                    let mut v = Vec::new();
                    for &a in &patch[patch_ptr[c]..patch_ptr[c + 1]] {
                        v.extend_from_slice(&patch[patch_ptr[a]..patch_ptr[a + 1]]);
                    }
                    v
                })
                .collect(),
        };
        let pattern = Pattern::from_adjacency(adjacency);
        let elem_bases = |pattern: &Pattern| -> Vec<[usize; 16]> {
            mesh.tets()
                .iter()
                .map(|t| {
                    let mut b = [0usize; 16];
                    for r in 0..4 {
                        for c in 0..4 {
                            b[4 * r + c] = pattern.block_base(t[r], t[c]);
                        }
                    }
                    b
                })
                .collect()
        };
        let elem_base = elem_bases(&pattern);
        let (part_nodes, elem_parts) = element_parts(&mesh, rayon::current_num_threads());
        let batches = crate::assembly::batch::batches_of(&elem_parts, &part_nodes, mesh.tets(), &geometry);

        let anp = (element == ElementKind::Tet4Anp).then(|| {
            let mut vol0 = vec![0.0; n];
            for (t, v) in mesh.tets().iter().zip(mesh.volumes()) {
                for &a in t {
                    vol0[a] += v / 4.0;
                }
            }
            let mut pair_ptr = vec![0usize];
            let mut pair_base = Vec::new();
            for a in 0..n {
                let p = &patch[patch_ptr[a]..patch_ptr[a + 1]];
                for &r in p {
                    for &c in p {
                        pair_base.push(pattern.block_base(r, c));
                    }
                }
                pair_ptr.push(pair_base.len());
            }
            let node_colours = colour(n, n, |a| patch[patch_ptr[a]..patch_ptr[a + 1]].iter().copied());
            let mut elem_slot = Vec::with_capacity(elems.len());
            for a in 0..n {
                let p = &patch[patch_ptr[a]..patch_ptr[a + 1]];
                for &e in &elems[elem_ptr[a]..elem_ptr[a + 1]] {
                    // Every node of an element around a is in a's patch (its definition).
                    elem_slot.push(mesh.tets()[e].map(|node| p.binary_search(&node).unwrap_or(0) as u32));
                }
            }
            let elem_pattern = Pattern::from_adjacency(ring1());
            let anp_elem_base = elem_bases(&elem_pattern);
            // Entry (3b + i, 3c + j) of the 1-ring pattern in the 2-ring one, block by block.
            let mut elem_to_model = vec![0usize; elem_pattern.nnz()];
            for c in 0..n {
                for &b in &elem_pattern.nbr[elem_pattern.ptr[c]..elem_pattern.ptr[c + 1]] {
                    let (eb, mb) = (elem_pattern.block_base(b, c), pattern.block_base(b, c));
                    for j in 0..3 {
                        for i in 0..3 {
                            elem_to_model[elem_pattern.entry(eb, c, i, j)] = pattern.entry(mb, c, i, j);
                        }
                    }
                }
            }
            AnpData {
                elem_pattern,
                elem_base: anp_elem_base,
                elem_to_model,
                elem_slot,
                vol0,
                elem_ptr: elem_ptr.clone(),
                elems: elems.clone(),
                patch_ptr: patch_ptr.clone(),
                patch: patch.clone(),
                pair_ptr,
                pair_base,
                node_colours,
            }
        });

        let free = FreePattern::new(&pattern, &constrained);

        // Loads.
        let boundary: std::collections::HashSet<[usize; 3]> = mesh
            .boundary_faces()
            .into_iter()
            .map(|mut f| {
                f.sort_unstable();
                f
            })
            .collect();
        let mut load_vectors = Vec::with_capacity(loads.len());
        for (k, load) in loads.iter().enumerate() {
            load.time().validate()?;
            let mut f = vec![0.0; 3 * n];
            match load {
                Load::NodalForce { nodes, force, .. } => {
                    crate::loads::check_distinct_nodes(nodes, &format!("load {k} (a nodal force)"))?;
                    if force.iter().any(|v| !v.is_finite()) {
                        return Err(Error::BoundaryCondition(format!(
                            "load {k}: non-finite force {force:?}"
                        )));
                    }
                    for &a in nodes {
                        if a >= n {
                            return Err(Error::BoundaryCondition(format!(
                                "load {k} names node {a}, but the mesh has {n} nodes"
                            )));
                        }
                        for i in 0..3 {
                            f[3 * a + i] += force[i];
                        }
                    }
                }
                Load::Traction { faces, .. } | Load::Pressure { faces, .. } => {
                    for face in faces {
                        if face.iter().any(|&a| a >= n) {
                            return Err(Error::BoundaryCondition(format!(
                                "load {k}: face {face:?} names a node beyond the mesh's {n}"
                            )));
                        }
                        let mut key = *face;
                        key.sort_unstable();
                        if !boundary.contains(&key) {
                            return Err(Error::BoundaryCondition(format!(
                                "load {k}: face {face:?} is not on the boundary of the mesh; surface loads act on boundary triangles"
                            )));
                        }
                        let x = face.map(|a| mesh.points()[a]);
                        // Area-weighted normal N dA = (x1 - x0) x (x2 - x0) / 2; a constant
                        // traction gives each corner a third of the face's resultant.
                        let na = cross(sub(x[1], x[0]), sub(x[2], x[0])).map(|c| c / 2.0);
                        let t = match load {
                            Load::Traction { traction, .. } => {
                                let area = (na[0] * na[0] + na[1] * na[1] + na[2] * na[2]).sqrt();
                                traction.map(|c| c * area)
                            }
                            Load::Pressure { pressure, .. } => na.map(|c| -pressure * c),
                            _ => unreachable!(),
                        };
                        for &a in face {
                            for i in 0..3 {
                                f[3 * a + i] += t[i] / 3.0;
                            }
                        }
                    }
                    if let Load::Traction { traction, .. } = load {
                        if traction.iter().any(|v| !v.is_finite()) {
                            return Err(Error::BoundaryCondition(format!("load {k}: non-finite traction")));
                        }
                    }
                    if let Load::Pressure { pressure, .. } = load {
                        if !pressure.is_finite() {
                            return Err(Error::BoundaryCondition(format!("load {k}: non-finite pressure")));
                        }
                    }
                }
                Load::BodyForce { density: b, .. } => {
                    if b.iter().any(|v| !v.is_finite()) {
                        return Err(Error::BoundaryCondition(format!("load {k}: non-finite body force")));
                    }
                    // Consistent nodal loads of a constant body force on a linear tet: V/4 each.
                    for (t, v) in mesh.tets().iter().zip(mesh.volumes()) {
                        for &a in t {
                            for i in 0..3 {
                                f[3 * a + i] += b[i] * v / 4.0;
                            }
                        }
                    }
                }
            }
            load_vectors.push(f);
        }

        Ok(Model {
            mesh,
            material,
            element,
            prony,
            density,
            dirichlet,
            loads,
            geometry,
            pattern,
            elem_base,
            part_nodes,
            elem_parts,
            batches,
            anp,
            constrained,
            free,
            load_vectors,
            id: NEXT_MODEL_ID.fetch_add(1, std::sync::atomic::Ordering::Relaxed),
        })
    }
}

impl Model {
    /// Starts a model from a validated mesh and a material.
    pub fn builder(mesh: TetMesh, material: Arc<dyn Hyperelastic>) -> ModelBuilder {
        ModelBuilder {
            mesh,
            material,
            element: None,
            prony: None,
            density: 1000.0,
            dirichlet: Vec::new(),
            loads: Vec::new(),
        }
    }

    /// The mesh.
    pub fn mesh(&self) -> &TetMesh {
        &self.mesh
    }
    /// The material.
    pub fn material(&self) -> &dyn Hyperelastic {
        self.material.as_ref()
    }
    /// The element formulation in use.
    pub fn element(&self) -> ElementKind {
        self.element
    }
    /// The Prony series, if viscoelastic.
    pub fn prony(&self) -> Option<&Prony> {
        self.prony.as_ref()
    }
    /// Mass density [kg/m^3].
    pub fn density(&self) -> f64 {
        self.density
    }
    /// Number of degrees of freedom (3 per node).
    pub fn n_dofs(&self) -> usize {
        3 * self.mesh.n_nodes()
    }
    /// Number of free (unconstrained) dofs.
    pub fn n_free(&self) -> usize {
        self.free.n()
    }
    /// Stored non-zeros of the global matrix (both triangles).
    pub fn nnz(&self) -> usize {
        self.pattern.nnz()
    }
    /// The pattern of the solver form's tangent (`assembly::global::evaluate_split`): the
    /// element part's 1-ring pattern for T4ANP, the model pattern otherwise.
    pub(crate) fn solver_form_pattern(&self) -> &Pattern {
        self.anp.as_ref().map_or(&self.pattern, |a| &a.elem_pattern)
    }
    /// Mask of constrained dofs (3N).
    pub fn constrained(&self) -> &[bool] {
        &self.constrained
    }

    /// External force vector (3N) at time t, scaled by `lambda`.
    pub(crate) fn external_force(&self, t: f64, lambda: f64, out: &mut [f64]) {
        out.iter_mut().for_each(|x| *x = 0.0);
        for (load, f) in self.loads.iter().zip(&self.load_vectors) {
            let s = lambda * load.time().eval(t);
            if s != 0.0 {
                out.iter_mut().zip(f).for_each(|(o, fi)| *o += s * fi);
            }
        }
    }

    /// Prescribed displacement at time t scaled by `lambda`, written into the constrained dofs
    /// of `u` (`build` guarantees that constraints sharing a dof prescribe the same value).
    pub(crate) fn prescribe(&self, t: f64, lambda: f64, u: &mut [f64]) {
        for bc in &self.dirichlet {
            let s = lambda * bc.time.eval(t);
            for &a in &bc.nodes {
                for i in 0..3 {
                    if bc.dofs[i] {
                        u[3 * a + i] = s * bc.value[i];
                    }
                }
            }
        }
    }
}

/// True when constraints `a` and `b` prescribe the same displacement u_i(t) = value_i f(t) in
/// direction `i` (same value and time function, or both a zero support).
fn same_prescription(a: &Dirichlet, b: &Dirichlet, i: usize) -> bool {
    (a.value[i] == 0.0 && b.value[i] == 0.0) || (a.value[i] == b.value[i] && a.time == b.time)
}

/// Splits the nodes into `n_parts` contiguous ranges holding about equal numbers of elements
/// (counted at their first node), and lists for each range the elements touching it. Meshes
/// numbered coherently (grid or bandwidth order) give compact parts, so few elements straddle
/// two parts and each part's matrix columns stay in cache.
fn element_parts(mesh: &TetMesh, n_parts: usize) -> (Vec<usize>, Vec<Vec<usize>>) {
    let n = mesh.n_nodes();
    let ne = mesh.n_tets();
    let n_parts = n_parts.clamp(1, n.max(1));
    let mut count = vec![0usize; n];
    for t in mesh.tets() {
        count[t[0]] += 1;
    }
    let mut part_nodes = vec![0usize];
    let mut acc = 0usize;
    for (a, c) in count.iter().enumerate() {
        acc += c;
        if part_nodes.len() < n_parts && acc * n_parts >= part_nodes.len() * ne {
            part_nodes.push(a + 1);
        }
    }
    while part_nodes.len() <= n_parts {
        part_nodes.push(n);
    }
    *part_nodes.last_mut().expect("non-empty") = n;
    let part_of = |a: usize| part_nodes.partition_point(|&p| p <= a) - 1;
    let mut elem_parts = vec![Vec::new(); n_parts];
    for (e, t) in mesh.tets().iter().enumerate() {
        let mut parts: [usize; 4] = t.map(part_of);
        parts.sort_unstable();
        for (k, &p) in parts.iter().enumerate() {
            if k == 0 || parts[k - 1] != p {
                elem_parts[p].push(e);
            }
        }
    }
    (part_nodes, elem_parts)
}

fn node_elements(mesh: &TetMesh) -> (Vec<usize>, Vec<usize>) {
    let n = mesh.n_nodes();
    let mut count = vec![0usize; n + 1];
    for t in mesh.tets() {
        for &a in t {
            count[a + 1] += 1;
        }
    }
    for a in 0..n {
        count[a + 1] += count[a];
    }
    let mut fill = count.clone();
    let mut elems = vec![0usize; count[n]];
    for (e, t) in mesh.tets().iter().enumerate() {
        for &a in t {
            elems[fill[a]] = e;
            fill[a] += 1;
        }
    }
    (count, elems)
}

fn node_patches(mesh: &TetMesh, elem_ptr: &[usize], elems: &[usize]) -> (Vec<usize>, Vec<usize>) {
    let n = mesh.n_nodes();
    let mut ptr = vec![0usize];
    let mut patch = Vec::new();
    let mut buf = Vec::new();
    for a in 0..n {
        buf.clear();
        for &e in &elems[elem_ptr[a]..elem_ptr[a + 1]] {
            buf.extend_from_slice(&mesh.tets()[e]);
        }
        buf.sort_unstable();
        buf.dedup();
        patch.extend_from_slice(&buf);
        ptr.push(patch.len());
    }
    (ptr, patch)
}

//! Greedy colouring so that items of one colour never touch the same resource (node), which lets
//! one colour be scattered in parallel without locks (as fenris-paradis does).

/// Colours `n_items` items whose resources are given by `resources(i)`; returns the items grouped
/// by colour. Greedy first-fit in item order: deterministic.
pub(crate) fn colour<F, R>(n_items: usize, n_resources: usize, resources: F) -> Vec<Vec<usize>>
where
    F: Fn(usize) -> R,
    R: IntoIterator<Item = usize>,
{
    // used[r] holds a bitset (64 colours per word) of the colours already touching resource r.
    let mut words = 1usize;
    let mut used: Vec<Vec<u64>> = vec![vec![0u64; words]; n_resources];
    let mut groups: Vec<Vec<usize>> = Vec::new();
    let mut forbidden: Vec<u64> = vec![0; words];
    for item in 0..n_items {
        let res: Vec<usize> = resources(item).into_iter().collect();
        forbidden.iter_mut().for_each(|w| *w = 0);
        for &r in &res {
            for (w, u) in forbidden.iter_mut().zip(&used[r]) {
                *w |= *u;
            }
        }
        let mut c = 0;
        while c < 64 * words && forbidden[c / 64] >> (c % 64) & 1 == 1 {
            c += 1;
        }
        if c == 64 * words {
            words += 1;
            forbidden.push(0);
            used.iter_mut().for_each(|u| u.push(0));
        }
        for &r in &res {
            used[r][c / 64] |= 1 << (c % 64);
        }
        if groups.len() <= c {
            groups.resize(c + 1, Vec::new());
        }
        groups[c].push(item);
    }
    groups
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn items_of_one_colour_share_no_resource() {
        // A chain of items i touching resources i and i+1 needs exactly two colours.
        let groups = colour(10, 11, |i| [i, i + 1]);
        assert_eq!(groups.len(), 2);
        for g in &groups {
            for w in g.windows(2) {
                assert!(w[1] > w[0] + 1);
            }
        }
        // 70 items all touching one resource need 70 colours (exercises the second bitset word).
        let groups = colour(70, 1, |_| [0]);
        assert_eq!(groups.len(), 70);
    }
}

//! Glob patterns for tensor names and token scopes: `*` matches any run of characters, `?` one
//! character; everything else matches itself.

pub fn glob_match(pattern: &str, name: &str) -> bool {
    let (p, n): (Vec<char>, Vec<char>) = (pattern.chars().collect(), name.chars().collect());
    // Iterative matcher with single-star backtracking: linear in practice, no recursion.
    let (mut pi, mut ni) = (0, 0);
    let (mut star, mut mark) = (None, 0);
    while ni < n.len() {
        if pi < p.len() && (p[pi] == '?' || p[pi] == n[ni]) {
            pi += 1;
            ni += 1;
        } else if pi < p.len() && p[pi] == '*' {
            star = Some(pi);
            mark = ni;
            pi += 1;
        } else if let Some(s) = star {
            pi = s + 1;
            mark += 1;
            ni = mark;
        } else {
            return false;
        }
    }
    while pi < p.len() && p[pi] == '*' {
        pi += 1;
    }
    pi == p.len()
}

#[cfg(test)]
mod tests {
    use super::glob_match;

    #[test]
    fn stars_and_question_marks_match_as_in_a_shell() {
        assert!(glob_match("*", ""));
        assert!(glob_match("head.*", "head.weight"));
        assert!(!glob_match("head.*", "backbone.head.weight"));
        assert!(glob_match("*.bias", "layer1.bias"));
        assert!(glob_match("fleet-a-*", "fleet-a-7"));
        assert!(!glob_match("fleet-a-*", "fleet-b-7"));
        assert!(glob_match("l?yer*.w", "layer12.w"));
        assert!(!glob_match("l?yer", "layer1"));
        assert!(glob_match("a*b*c", "axxbyyc"));
        assert!(!glob_match("a*b*c", "axxbyy"));
    }
}

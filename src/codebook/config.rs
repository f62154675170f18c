//! Codebook configuration: the request a client sends, presets (`Preset` in api/openapi.yaml),
//! defaults (api/README.md), and the resolved form that is stored and compared ("same config
//! again" means same resolved config).

use serde::{Deserialize, Serialize};

use crate::math::leverage::LeverageParams;
pub use crate::math::leverage::Normalization;
use crate::math::projection::{ProjectionKind, PROJECTION_VERSION};

pub const DEFAULT_FINGERPRINT_DIM: usize = 1024;
pub const MAX_FINGERPRINT_DIM: usize = 16_384;
pub const MAX_FEATURE_DIM: usize = 1 << 26;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Preset {
    Paper,
    Released,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WeightsKind {
    Leverage,
    Uniform,
}

/// The merge methods (README, "Merge methods"; api/openapi.yaml, `Method`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MethodName {
    SignConsistent,
    Ties,
    Linear,
    TaskArithmetic,
    DareLinear,
    DareTies,
    Breadcrumbs,
    BreadcrumbsTies,
    Della,
    DellaLinear,
    Slerp,
    Nuslerp,
    Multislerp,
    Karcher,
    ModelStock,
    Sce,
}

impl MethodName {
    pub const ALL: [MethodName; 16] = [
        MethodName::SignConsistent,
        MethodName::Ties,
        MethodName::Linear,
        MethodName::TaskArithmetic,
        MethodName::DareLinear,
        MethodName::DareTies,
        MethodName::Breadcrumbs,
        MethodName::BreadcrumbsTies,
        MethodName::Della,
        MethodName::DellaLinear,
        MethodName::Slerp,
        MethodName::Nuslerp,
        MethodName::Multislerp,
        MethodName::Karcher,
        MethodName::ModelStock,
        MethodName::Sce,
    ];

    pub fn parse(s: &str) -> Option<MethodName> {
        MethodName::ALL.into_iter().find(|m| m.as_str() == s)
    }
    pub fn as_str(&self) -> &'static str {
        match self {
            MethodName::SignConsistent => "sign_consistent",
            MethodName::Ties => "ties",
            MethodName::Linear => "linear",
            MethodName::TaskArithmetic => "task_arithmetic",
            MethodName::DareLinear => "dare_linear",
            MethodName::DareTies => "dare_ties",
            MethodName::Breadcrumbs => "breadcrumbs",
            MethodName::BreadcrumbsTies => "breadcrumbs_ties",
            MethodName::Della => "della",
            MethodName::DellaLinear => "della_linear",
            MethodName::Slerp => "slerp",
            MethodName::Nuslerp => "nuslerp",
            MethodName::Multislerp => "multislerp",
            MethodName::Karcher => "karcher",
            MethodName::ModelStock => "model_stock",
            MethodName::Sce => "sce",
        }
    }
    /// `renormalize` when neither the request nor the codebook says: the paper normalises over
    /// all K for sign_consistent; TIES (mergekit) divides by the kept weights.
    pub fn default_renormalize(&self) -> bool {
        matches!(self, MethodName::Ties)
    }
    /// Whether the method always reads the codebook's base (`nuslerp` and `multislerp` do
    /// with `use_base`).
    pub fn needs_base(&self) -> bool {
        match self {
            MethodName::Slerp | MethodName::ModelStock => true,
            m if m.is_geometric() => false,
            m => !matches!(m, MethodName::SignConsistent | MethodName::Linear),
        }
    }
    /// mergekit's geometric merges (a pass for each tensor's norms and dot products first).
    pub fn is_geometric(&self) -> bool {
        matches!(
            self,
            MethodName::Slerp
                | MethodName::Nuslerp
                | MethodName::Multislerp
                | MethodName::Karcher
                | MethodName::ModelStock
        )
    }
    /// mergekit's task-vector family, whose parameters are mergekit's `normalize` (and, for
    /// DARE, `rescale`) instead of `renormalize`.
    pub fn is_task_vector(&self) -> bool {
        self.needs_base()
            && !matches!(self, MethodName::Ties | MethodName::Sce)
            && !self.is_geometric()
    }
    /// Whether the method drops elements at random (DARE), with `rescale` and `seed`.
    pub fn is_dare(&self) -> bool {
        matches!(self, MethodName::DareLinear | MethodName::DareTies)
    }
    /// Whether the method cuts by magnitude rank (Model Breadcrumbs), with `gamma`.
    pub fn is_breadcrumbs(&self) -> bool {
        matches!(self, MethodName::Breadcrumbs | MethodName::BreadcrumbsTies)
    }
    /// Whether the method drops by magnitude-ranked chance (DELLA), with `epsilon`, `rescale`
    /// and `seed`.
    pub fn is_della(&self) -> bool {
        matches!(self, MethodName::Della | MethodName::DellaLinear)
    }
    /// mergekit 0.1.5's default `normalize`: true for della, false for the rest of the
    /// task-vector family.
    pub fn default_normalize(&self) -> bool {
        *self == MethodName::Della
    }
    /// mergekit 0.1.5's default `rescale` of the DARE and DELLA methods: true.
    pub fn default_rescale(&self) -> bool {
        true
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Eviction {
    LowestLeverage,
    Oldest,
}

/// What a client may send to `PUT /v1/codebooks/{name}`. Every field is optional.
#[derive(Clone, Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ConfigRequest {
    pub preset: Option<Preset>,
    pub fingerprint_dim: Option<usize>,
    pub feature_dim: Option<usize>,
    pub projection: Option<ProjectionKind>,
    pub seed: Option<u64>,
    pub lambda: Option<f64>,
    pub normalization: Option<Normalization>,
    pub center: Option<bool>,
    pub top_k: Option<usize>,
    pub weights: Option<WeightsKind>,
    pub method: Option<MethodName>,
    pub renormalize: Option<bool>,
    pub density: Option<f64>,
    pub scale: Option<f64>,
    pub capacity: Option<u64>,
    pub eviction: Option<Eviction>,
}

/// The stored, fully resolved configuration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CodebookConfig {
    pub preset: Option<Preset>,
    pub fingerprint_dim: usize,
    pub feature_dim: Option<usize>,
    pub projection: ProjectionKind,
    pub projection_version: u32,
    pub seed: u64,
    pub lambda: f64,
    pub normalization: Normalization,
    pub center: bool,
    pub top_k: usize,
    pub weights: WeightsKind,
    pub method: MethodName,
    /// For merges with `method` (a request for another method gets that method's default).
    /// None: the method's own default (see [`MethodName::default_renormalize`]).
    pub renormalize: Option<bool>,
    pub density: f64,
    pub scale: f64,
    pub capacity: Option<u64>,
    pub eviction: Eviction,
}

impl CodebookConfig {
    /// The codebook's own leverage parameters (a request may override them).
    pub fn leverage_params(&self) -> LeverageParams {
        LeverageParams {
            lambda: self.lambda,
            normalization: self.normalization,
            center: self.center,
            top_k: self.top_k,
        }
    }
}

impl ConfigRequest {
    pub fn resolve(self) -> Result<CodebookConfig, String> {
        let mut c = CodebookConfig {
            preset: self.preset,
            fingerprint_dim: DEFAULT_FINGERPRINT_DIM,
            feature_dim: None,
            projection: ProjectionKind::Srht,
            projection_version: PROJECTION_VERSION,
            seed: 0,
            lambda: 1e-3,
            normalization: Normalization::Rows,
            center: false,
            top_k: 5,
            weights: WeightsKind::Leverage,
            method: MethodName::SignConsistent,
            renormalize: None,
            density: 1.0,
            scale: 1.0,
            capacity: None,
            eviction: Eviction::LowestLeverage,
        };
        match self.preset {
            Some(Preset::Paper) => {
                c.renormalize = Some(false);
            }
            Some(Preset::Released) => {
                c.center = true;
                c.weights = WeightsKind::Uniform;
                c.method = MethodName::Ties;
                c.density = 0.9;
                c.scale = 0.85;
                c.renormalize = Some(true);
            }
            None => {}
        }
        macro_rules! take {
            ($($f:ident),*) => { $( if let Some(v) = self.$f { c.$f = v; } )* };
        }
        take!(
            fingerprint_dim,
            projection,
            seed,
            lambda,
            normalization,
            center,
            top_k,
            weights,
            method,
            density,
            scale,
            eviction
        );
        c.feature_dim = self.feature_dim.or(c.feature_dim);
        c.renormalize = self.renormalize.or(c.renormalize);
        c.capacity = self.capacity.or(c.capacity);
        c.validate()?;
        Ok(c)
    }
}

impl CodebookConfig {
    pub fn validate(&self) -> Result<(), String> {
        if self.fingerprint_dim == 0 || self.fingerprint_dim > MAX_FINGERPRINT_DIM {
            return Err(format!(
                "fingerprint_dim must be between 1 and {MAX_FINGERPRINT_DIM}, got {}",
                self.fingerprint_dim
            ));
        }
        if let Some(d) = self.feature_dim {
            if d == 0 || d > MAX_FEATURE_DIM {
                return Err(format!(
                    "feature_dim must be between 1 and {MAX_FEATURE_DIM}, got {d}"
                ));
            }
        }
        validate_lambda(self.lambda)?;
        if self.top_k == 0 {
            return Err("top_k must be at least 1".into());
        }
        validate_density(self.density)?;
        validate_scale(self.scale)?;
        if self.capacity == Some(0) {
            return Err("capacity must be at least 1 (leave it out for no bound)".into());
        }
        Ok(())
    }
}

pub fn validate_lambda(lambda: f64) -> Result<(), String> {
    if !(lambda.is_finite() && lambda > 0.0) {
        return Err(format!("lambda must be a finite number > 0, got {lambda}"));
    }
    Ok(())
}

pub fn validate_density(density: f64) -> Result<(), String> {
    if !(density > 0.0 && density <= 1.0) {
        return Err(format!("density must be in (0, 1], got {density}"));
    }
    Ok(())
}

pub fn validate_scale(scale: f64) -> Result<(), String> {
    if !scale.is_finite() {
        return Err(format!("scale must be a finite number, got {scale}"));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn resolve(json: &str) -> Result<CodebookConfig, String> {
        serde_json::from_str::<ConfigRequest>(json)
            .map_err(|e| e.to_string())?
            .resolve()
    }

    #[test]
    fn released_preset_sets_the_released_codes_values_and_explicit_fields_win() {
        let c = resolve(r#"{"preset":"released","scale":0.5}"#).unwrap();
        assert_eq!(c.method, MethodName::Ties);
        assert!(c.center);
        assert_eq!(c.weights, WeightsKind::Uniform);
        assert_eq!(c.density, 0.9);
        assert_eq!(c.scale, 0.5);
        assert_eq!(c.renormalize, Some(true));
        assert_eq!(c.top_k, 5);
        assert_eq!(c.lambda, 1e-3);
    }

    #[test]
    fn paper_preset_is_the_default_maths() {
        let c = resolve(r#"{"preset":"paper"}"#).unwrap();
        assert_eq!(c.normalization, Normalization::Rows);
        assert!(!c.center);
        assert_eq!(c.method, MethodName::SignConsistent);
        assert_eq!(c.weights, WeightsKind::Leverage);
        assert_eq!(c.renormalize, Some(false));
    }

    #[test]
    fn bad_fields_are_rejected_with_the_field_named() {
        assert!(resolve(r#"{"lambda":0}"#).unwrap_err().contains("lambda"));
        assert!(resolve(r#"{"density":1.5}"#)
            .unwrap_err()
            .contains("density"));
        assert!(resolve(r#"{"top_k":0}"#).unwrap_err().contains("top_k"));
        assert!(resolve(r#"{"lamda":1}"#).unwrap_err().contains("lamda"));
    }
}

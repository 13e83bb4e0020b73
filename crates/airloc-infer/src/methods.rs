//! The relocalization methods of the paper's Tables I and II, each stated once in `FACTS`:
//! what it scores rooms by, what it needs, how its scores are read, and the paper's row.
//! Adding a method is a variant here, its row of `FACTS`, and (for a new kind of score) a
//! branch of `crate::score::raw_scores`.

use serde::Serialize;

use crate::encoders::Encoders;
use crate::places::Wants;
use crate::{InferError, Result};

/// A relocalization method.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum Method {
    /// Appearance with geometry where the appearance gap is small (the paper's AirLoc).
    Airloc,
    /// Appearance alone ("AirLoc w/o geometry").
    Appearance,
    /// One NetVLAD vector per image over all its keypoints.
    Netvlad,
    /// The mean of the NetVLAD object vectors (Baseline 1).
    NetvladMean,
    /// Object-level matching with the GCN encoder.
    Gcn,
    /// The mean of the GCN object vectors (Baseline 2).
    GcnMean,
    /// Rooms ranked by the geometry module alone, `G = r_r · r_q` (paper eq. 8): not a row of
    /// the paper, the measure of what the geometry module learnt.
    Geometry,
}

/// The raw `rooms x queries` score a method ranks by.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub(crate) enum Raw {
    /// `Σ_{o_q} max_{o_r} cos` over NetVLAD objects (paper eq. 3).
    Appearance,
    /// The same over GCN objects.
    GcnObjects,
    /// `1 - |a_r - b_q|` of whole-image NetVLAD vectors.
    ImageVlad,
    /// `1 - |a_r - b_q|` of the mean NetVLAD object vectors.
    NetvladMean,
    /// `1 - |a_r - b_q|` of the mean GCN object vectors.
    GcnMean,
    /// `r_r · r_q` of the geometry module's room embeddings (paper eq. 8).
    Geometry,
}

impl Raw {
    /// Computed from GCN object descriptors (so it needs GCN weights).
    pub(crate) fn uses_gcn(self) -> bool {
        matches!(self, Raw::GcnObjects | Raw::GcnMean)
    }

    /// Computed from the geometry module's room embeddings.
    pub(crate) fn uses_geometry(self) -> bool {
        self == Raw::Geometry
    }
}

/// Everything the code knows about one method.
#[derive(Debug, Clone, Copy)]
pub struct Facts {
    pub(crate) method: Method,
    /// On the command line, in the API and in reports.
    pub(crate) name: &'static str,
    pub(crate) raw: Raw,
    /// Asks the geometry module where the appearance gap is within T_diff (paper eq. 9): needs
    /// geometry weights, and the database keeps its rooms' embeddings.
    pub geometry: bool,
    /// Its score columns are normalised over rooms for precision/recall (object matching sums
    /// grow with the objects; `1 - distance` is already bounded).
    pub(crate) normalises: bool,
    /// The paper's row in Table I (for `appearance`, Table IV's "w/o geometry"): accuracies in
    /// percent at K = 1, 2, 3, 5, 10 (as many as it published).
    pub(crate) paper: &'static [f64],
    /// How close the synthetic world is held to the paper at K = 1, 2, 3 (points), for the
    /// methods it is calibrated with.
    pub(crate) calibration: Option<f64>,
}

/// The methods, in table order.
pub(crate) const FACTS: [Facts; 7] = [
    Facts {
        method: Method::Airloc,
        name: "airloc",
        raw: Raw::Appearance,
        geometry: true,
        normalises: true,
        paper: &[75.35, 87.26, 91.75, 94.35, 98.32],
        calibration: None,
    },
    Facts {
        method: Method::Appearance,
        name: "appearance",
        raw: Raw::Appearance,
        geometry: false,
        normalises: true,
        paper: &[74.14, 85.86, 90.97],
        calibration: Some(3.0),
    },
    Facts {
        method: Method::Netvlad,
        name: "netvlad",
        raw: Raw::ImageVlad,
        geometry: false,
        normalises: false,
        paper: &[58.01, 74.16, 79.89, 90.02, 95.37],
        calibration: Some(5.0),
    },
    Facts {
        method: Method::NetvladMean,
        name: "netvlad-mean",
        raw: Raw::NetvladMean,
        geometry: false,
        normalises: false,
        paper: &[40.64, 61.55, 69.88, 78.69, 84.81],
        calibration: None,
    },
    Facts {
        method: Method::Gcn,
        name: "gcn",
        raw: Raw::GcnObjects,
        geometry: false,
        normalises: true,
        paper: &[61.31, 76.57, 86.30, 91.61, 96.62],
        calibration: None,
    },
    Facts {
        method: Method::GcnMean,
        name: "gcn-mean",
        raw: Raw::GcnMean,
        geometry: false,
        normalises: false,
        paper: &[41.31, 49.14, 51.65, 61.67, 65.64],
        calibration: None,
    },
    Facts {
        method: Method::Geometry,
        name: "geometry",
        raw: Raw::Geometry,
        geometry: false,
        normalises: false,
        paper: &[],
        calibration: None,
    },
];

// `Method::facts` indexes FACTS by the variant: the rows are in the enum's order.
const _: () = {
    let mut i = 0;
    while i < FACTS.len() {
        assert!(FACTS[i].method as usize == i);
        i += 1;
    }
};

impl Method {
    /// Every method, in table order.
    pub const ALL: [Method; FACTS.len()] = {
        let mut all = [Method::Airloc; FACTS.len()];
        let mut i = 0;
        while i < FACTS.len() {
            all[i] = FACTS[i].method;
            i += 1;
        }
        all
    };

    /// This method's row of `FACTS`.
    pub fn facts(self) -> &'static Facts {
        &FACTS[self as usize]
    }

    /// The name used on the command line and in reports.
    pub fn name(self) -> &'static str {
        self.facts().name
    }

    /// The method of a name ([`Method::name`]; `_` for `-` allowed).
    pub fn parse(s: &str) -> Result<Method> {
        let s = s.trim().replace('_', "-");
        Method::ALL
            .into_iter()
            .find(|m| m.name() == s)
            .ok_or_else(|| {
                InferError::Input(format!(
                    "unknown method `{s}`: expected one of {}",
                    Method::ALL.map(Method::name).join(", ")
                ))
            })
    }

    /// The weights it needs beside NetVLAD's: `(geometry, gcn)`.
    pub(crate) fn needs_weights(self) -> (bool, bool) {
        let f = self.facts();
        (f.geometry || f.raw.uses_geometry(), f.raw.uses_gcn())
    }

    /// The methods that `enc`'s weights allow, in table order.
    pub fn available(enc: &Encoders) -> Vec<Method> {
        let (geometry, gcn) = (enc.geometry().is_some(), enc.gcn().is_some());
        Method::ALL
            .into_iter()
            .filter(|m| {
                let (g, c) = m.needs_weights();
                (!g || geometry) && (!c || gcn)
            })
            .collect()
    }

    /// An error naming the weights this method lacks in `enc`, if it lacks any.
    pub(crate) fn check_weights(self, enc: &Encoders) -> Result<()> {
        let (g, c) = self.needs_weights();
        if g && enc.geometry().is_none() {
            return Err(InferError::Input(format!(
                "the {} method needs geometry weights (--geometry)",
                self.name()
            )));
        }
        if c && enc.gcn().is_none() {
            return Err(InferError::Input(format!(
                "the {} method needs GCN weights (--gcn)",
                self.name()
            )));
        }
        Ok(())
    }

    /// What a database needs for this method.
    pub fn wants(self) -> Wants {
        let f = self.facts();
        Wants {
            geometry: f.geometry || f.raw.uses_geometry(),
            image_vlad: f.raw == Raw::ImageVlad,
            gcn: f.raw.uses_gcn(),
        }
    }

    /// What a query of this method computes besides its NetVLAD objects (its geometry is
    /// embedded on demand, when its appearance gap asks for it).
    pub(crate) fn query_wants(self) -> Wants {
        self.wants().for_queries()
    }

    /// Is the appearance gap `top1 - top2` part of its answer?
    pub fn reports_gap(self) -> bool {
        self.facts().raw == Raw::Appearance
    }
}

/// The union of what `methods` need.
pub fn wants_of(methods: &[Method]) -> Wants {
    methods.iter().fold(Wants::default(), |a, m| {
        let w = m.wants();
        Wants {
            geometry: a.geometry || w.geometry,
            image_vlad: a.image_vlad || w.image_vlad,
            gcn: a.gcn || w.gcn,
        }
    })
}

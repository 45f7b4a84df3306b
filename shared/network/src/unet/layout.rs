//! Where every parameter of the U-Net lives in one flat `f32` vector, under which
//! `ConditionalUnet1D` state-dict name, and the convolution geometries.
//!
//! One flat vector (instead of a struct of tensors) keeps the optimiser, the EMA, checkpoints and
//! finite-difference tests one loop each. Linear weights are stored as PyTorch stores them
//! (out × in); convolution weights are repacked into the GEMM layout `Wm` (out × taps·in, tap-major:
//! `Wm[o, q·in + c]`) so that a convolution is `im2col(x) · Wmᵀ`; [`Layout::from_torch`] and
//! [`Layout::to_torch`] convert at the file boundary.

use rand::Rng;

use super::arch::UnetArchitecture;

/// How a tensor is stored and what its PyTorch module is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TensorKind {
    /// `nn.Linear.weight`, out × in (same layout inside).
    LinearWeight { out: usize, inp: usize },
    /// `nn.Conv1d.weight`, PyTorch [out, in, k]; inside `Wm` (out × k·in).
    ConvWeight { out: usize, inp: usize, k: usize },
    /// `nn.ConvTranspose1d.weight`, PyTorch [in, out, k]; inside `Wm` (out × k·in).
    ConvTransposeWeight { inp: usize, out: usize, k: usize },
    /// A bias, initialised U(−1/√fan_in, 1/√fan_in) like its layer's weight.
    Bias { len: usize, fan_in: usize },
    /// `nn.GroupNorm.weight` (γ, initialised to 1).
    NormWeight { len: usize },
    /// `nn.GroupNorm.bias` (β, initialised to 0).
    NormBias { len: usize },
}

impl TensorKind {
    pub fn len(&self) -> usize {
        match *self {
            Self::LinearWeight { out, inp } => out * inp,
            Self::ConvWeight { out, inp, k } | Self::ConvTransposeWeight { inp, out, k } => {
                out * inp * k
            }
            Self::Bias { len, .. } | Self::NormWeight { len } | Self::NormBias { len } => len,
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The tensor's shape in the PyTorch state dict.
    pub fn torch_shape(&self) -> Vec<usize> {
        match *self {
            Self::LinearWeight { out, inp } => vec![out, inp],
            Self::ConvWeight { out, inp, k } => vec![out, inp, k],
            Self::ConvTransposeWeight { inp, out, k } => vec![inp, out, k],
            Self::Bias { len, .. } | Self::NormWeight { len } | Self::NormBias { len } => {
                vec![len]
            }
        }
    }

    /// AdamW's decoupled weight decay applies to weight matrices and kernels only.
    pub fn decays(&self) -> bool {
        matches!(
            self,
            Self::LinearWeight { .. } | Self::ConvWeight { .. } | Self::ConvTransposeWeight { .. }
        )
    }
}

/// One named tensor of the flat parameter vector.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TensorSlot {
    /// State-dict name, e.g. `down_modules.0.1.blocks.0.block.0.weight`.
    pub name: String,
    pub kind: TensorKind,
    /// First element in the flat vector.
    pub offset: usize,
}

impl TensorSlot {
    pub fn range(&self) -> std::ops::Range<usize> {
        self.offset..self.offset + self.kind.len()
    }
}

/// A linear layer: weight offset (out × in), bias offset (out).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Lin {
    pub w: usize,
    pub b: usize,
    pub inp: usize,
    pub out: usize,
}

/// A 1-D convolution as a tap gather + GEMM: output step t of a sample reads input steps
/// `src[t·taps + q]` (−1: zero padding) for q = 0..taps, then `y = cols · Wmᵀ + b`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Conv {
    /// `Wm` offset (out × taps·inp), bias offset (out).
    pub w: usize,
    pub b: usize,
    pub inp: usize,
    pub out: usize,
    pub taps: usize,
    /// Input and output steps per sample.
    pub t_in: usize,
    pub t_out: usize,
    /// t_out × taps source steps (−1 = padding).
    pub src: Vec<i32>,
    /// Per output step, the runs of taps that read consecutive valid input steps, as
    /// (first tap, first source step, taps in the run): im2col copies each run at once and never
    /// writes the padding taps (their columns stay at the zero the buffer was allocated with).
    pub runs: Vec<Vec<(usize, usize, usize)>>,
    /// The taps that some output step reads from a valid input step. The others only ever read
    /// padding, so im2col leaves them out and the GEMMs use only the columns
    /// `live.start·in..live.end·in` of `Wm` (why: at these plans' short horizons the deepest
    /// levels run at 1–2 steps, where a 5-tap kernel reads 1–3 real steps — without this most of
    /// their FLOPs would multiply padding zeros). Exact: the left-out products are 0.
    pub live: std::ops::Range<usize>,
}

impl Conv {
    /// A convolution whose one live tap reads output step t's own input step (a 1×1 convolution,
    /// or a wider kernel at a horizon of 1): its im2col is the input itself, so it runs on the
    /// input directly.
    pub fn is_pointwise(&self) -> bool {
        self.live.len() == 1
            && self.t_in == self.t_out
            && self
                .runs
                .iter()
                .enumerate()
                .all(|(t, r)| r[..] == [(self.live.start, t, 1)])
    }

    /// Width of an im2col row: live taps × input channels.
    pub fn cols(&self) -> usize {
        self.live.len() * self.inp
    }

    /// Width of a `Wm` row: all taps × input channels.
    pub fn weight_cols(&self) -> usize {
        self.taps * self.inp
    }
}

/// GroupNorm affine parameters γ, β (offsets) over `c` channels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Norm {
    pub g: usize,
    pub b: usize,
    pub c: usize,
}

/// `Conv1dBlock`: convolution → GroupNorm → Mish.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ConvBlock {
    pub conv: Conv,
    pub norm: Norm,
}

/// `ConditionalResidualBlock1D`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Crb {
    pub block0: ConvBlock,
    pub block1: ConvBlock,
    /// FiLM: Mish(g) → [scale | bias] (2·out) or bias (out).
    pub film: Lin,
    /// 1×1 convolution on the skip path when in ≠ out.
    pub residual: Option<Conv>,
    pub inp: usize,
    pub out: usize,
    /// Steps per sample at this block's resolution.
    pub t: usize,
}

/// One down level: two residual blocks, then (all but the last level) a stride-2 convolution.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DownLevel {
    pub a: Crb,
    pub b: Crb,
    pub down: Option<Conv>,
}

/// One up level: the skip concatenated to the input, two residual blocks, a transposed
/// convolution that doubles the horizon.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct UpLevel {
    pub a: Crb,
    pub b: Crb,
    pub up: Conv,
    /// Channels of the incoming path and of the skip concatenated after it.
    pub path: usize,
    pub skip: usize,
    /// The down level whose skip this level consumes.
    pub skip_level: usize,
}

/// Every layer of the network with its parameter offsets, in forward order.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Layout {
    pub tensors: Vec<TensorSlot>,
    /// Length of the flat parameter vector.
    pub total: usize,
    pub step1: Lin,
    pub step2: Lin,
    pub down: Vec<DownLevel>,
    pub mid: [Crb; 2],
    pub up: Vec<UpLevel>,
    pub final_block: ConvBlock,
    pub final_conv: Conv,
}

/// Which convolution geometry.
#[derive(Debug, Clone, Copy)]
enum Geometry {
    /// Kernel k, stride 1, padding k/2.
    Same(usize),
    /// Kernel 3, stride 2, padding 1 (`Downsample1d`).
    Down,
    /// Transposed kernel 4, stride 2, padding 1 (`Upsample1d`).
    Up,
}

fn gather_table(g: Geometry, t_in: usize) -> (usize, usize, Vec<i32>) {
    let ti = t_in as i64;
    let inside = |s: i64| if (0..ti).contains(&s) { s as i32 } else { -1 };
    match g {
        Geometry::Same(k) => {
            let p = (k / 2) as i64;
            let src = (0..ti)
                .flat_map(|t| (0..k as i64).map(move |q| t + q - p))
                .map(inside)
                .collect();
            (k, t_in, src)
        }
        Geometry::Down => {
            let t_out = t_in.div_ceil(2);
            let src = (0..t_out as i64)
                .flat_map(|t| (0..3).map(move |q| 2 * t - 1 + q))
                .map(inside)
                .collect();
            (3, t_out, src)
        }
        Geometry::Up => {
            // y[j] = Σ_k x[i]·W[:, :, k] over j = 2i − 1 + k, i.e. i = (j + 1 − k)/2 when whole.
            let t_out = 2 * t_in;
            let src = (0..t_out as i64)
                .flat_map(|j| {
                    (0..4).map(move |k| {
                        let num = j + 1 - k;
                        if num.rem_euclid(2) == 0 { num / 2 } else { -1 }
                    })
                })
                .map(inside)
                .collect();
            (4, t_out, src)
        }
    }
}

/// The smallest tap range covering every run (`0..0` if no tap ever reads an input step).
fn live_taps(runs: &[Vec<(usize, usize, usize)>]) -> std::ops::Range<usize> {
    let all = runs.iter().flatten();
    let lo = all.clone().map(|&(q, _, _)| q).min().unwrap_or(0);
    let hi = all.map(|&(q, _, n)| q + n).max().unwrap_or(0);
    lo..hi.max(lo)
}

struct Builder {
    tensors: Vec<TensorSlot>,
    total: usize,
}

impl Builder {
    fn add(&mut self, name: String, kind: TensorKind) -> usize {
        let offset = self.total;
        self.total += kind.len();
        self.tensors.push(TensorSlot { name, kind, offset });
        offset
    }

    fn lin(&mut self, prefix: &str, inp: usize, out: usize) -> Lin {
        let w = self.add(
            format!("{prefix}.weight"),
            TensorKind::LinearWeight { out, inp },
        );
        let b = self.add(
            format!("{prefix}.bias"),
            TensorKind::Bias {
                len: out,
                fan_in: inp,
            },
        );
        Lin { w, b, inp, out }
    }

    fn conv(&mut self, prefix: &str, inp: usize, out: usize, g: Geometry, t_in: usize) -> Conv {
        let (taps, t_out, src) = gather_table(g, t_in);
        let runs: Vec<Vec<(usize, usize, usize)>> = src
            .chunks_exact(taps)
            .map(|row| {
                let mut v: Vec<(usize, usize, usize)> = Vec::new();
                for (q, &s) in row.iter().enumerate() {
                    if s < 0 {
                        continue;
                    }
                    match v.last_mut() {
                        Some((q0, s0, n)) if *q0 + *n == q && *s0 + *n == s as usize => *n += 1,
                        _ => v.push((q, s as usize, 1)),
                    }
                }
                v
            })
            .collect();
        let live = live_taps(&runs);
        let (kind, fan_in) = match g {
            Geometry::Up => (
                TensorKind::ConvTransposeWeight { inp, out, k: taps },
                out * taps,
            ),
            _ => (TensorKind::ConvWeight { out, inp, k: taps }, inp * taps),
        };
        let w = self.add(format!("{prefix}.weight"), kind);
        let b = self.add(
            format!("{prefix}.bias"),
            TensorKind::Bias { len: out, fan_in },
        );
        Conv {
            w,
            b,
            inp,
            out,
            taps,
            t_in,
            t_out,
            src,
            runs,
            live,
        }
    }

    fn norm(&mut self, prefix: &str, c: usize) -> Norm {
        let g = self.add(
            format!("{prefix}.weight"),
            TensorKind::NormWeight { len: c },
        );
        let b = self.add(format!("{prefix}.bias"), TensorKind::NormBias { len: c });
        Norm { g, b, c }
    }

    fn conv_block(
        &mut self,
        prefix: &str,
        inp: usize,
        out: usize,
        k: usize,
        t: usize,
    ) -> ConvBlock {
        ConvBlock {
            conv: self.conv(&format!("{prefix}.block.0"), inp, out, Geometry::Same(k), t),
            norm: self.norm(&format!("{prefix}.block.1"), out),
        }
    }

    fn crb(
        &mut self,
        prefix: &str,
        arch: &UnetArchitecture,
        inp: usize,
        out: usize,
        t: usize,
    ) -> Crb {
        let k = arch.kernel_size;
        let block0 = self.conv_block(&format!("{prefix}.blocks.0"), inp, out, k, t);
        let block1 = self.conv_block(&format!("{prefix}.blocks.1"), out, out, k, t);
        let film_out = if arch.film_scale { 2 * out } else { out };
        let film = self.lin(
            &format!("{prefix}.cond_encoder.1"),
            arch.global_dim(),
            film_out,
        );
        let residual = (inp != out).then(|| {
            self.conv(
                &format!("{prefix}.residual_conv"),
                inp,
                out,
                Geometry::Same(1),
                t,
            )
        });
        Crb {
            block0,
            block1,
            film,
            residual,
            inp,
            out,
            t,
        }
    }
}

impl Layout {
    /// The layout of `arch` (assumed valid: see [`UnetArchitecture::validate`]).
    pub fn new(arch: &UnetArchitecture) -> Self {
        let mut b = Builder {
            tensors: Vec::new(),
            total: 0,
        };
        let e = arch.time_embed_dim;
        let step1 = b.lin("diffusion_step_encoder.1", e, 4 * e);
        let step2 = b.lin("diffusion_step_encoder.3", 4 * e, e);
        let levels = arch.levels();
        let in_out = arch.in_out();
        let mut t = arch.horizon;
        let mut down = Vec::with_capacity(levels);
        for (i, &(inp, out)) in in_out.iter().enumerate() {
            let p = format!("down_modules.{i}");
            let a = b.crb(&format!("{p}.0"), arch, inp, out, t);
            let bb = b.crb(&format!("{p}.1"), arch, out, out, t);
            let dn = (i + 1 < levels)
                .then(|| b.conv(&format!("{p}.2.conv"), out, out, Geometry::Down, t));
            if let Some(d) = &dn {
                t = d.t_out;
            }
            down.push(DownLevel { a, b: bb, down: dn });
        }
        let last = arch.down_dims[levels - 1];
        let mid = [
            b.crb("mid_modules.0", arch, last, last, t),
            b.crb("mid_modules.1", arch, last, last, t),
        ];
        let mut up = Vec::with_capacity(levels - 1);
        for (j, &(dim_in, dim_out)) in in_out[1..].iter().rev().enumerate() {
            let p = format!("up_modules.{j}");
            let a = b.crb(&format!("{p}.0"), arch, 2 * dim_out, dim_in, t);
            let bb = b.crb(&format!("{p}.1"), arch, dim_in, dim_in, t);
            let upc = b.conv(&format!("{p}.2.conv"), dim_in, dim_in, Geometry::Up, t);
            t = upc.t_out;
            up.push(UpLevel {
                a,
                b: bb,
                up: upc,
                path: dim_out,
                skip: dim_out,
                skip_level: levels - 1 - j,
            });
        }
        let d0 = arch.down_dims[0];
        let final_block = b.conv_block("final_conv.0", d0, d0, arch.kernel_size, t);
        let final_conv = b.conv(
            "final_conv.1",
            d0,
            arch.transition_dim,
            Geometry::Same(1),
            t,
        );
        Self {
            tensors: b.tensors,
            total: b.total,
            step1,
            step2,
            down,
            mid,
            up,
            final_block,
            final_conv,
        }
    }

    /// PyTorch's default initialisation: Linear / Conv weights and biases
    /// U(−1/√fan_in, 1/√fan_in), GroupNorm γ = 1, β = 0.
    pub fn init(&self, rng: &mut impl Rng) -> Vec<f32> {
        let mut p = vec![0.0f32; self.total];
        for t in &self.tensors {
            let fan_in = match t.kind {
                TensorKind::LinearWeight { inp, .. } => inp,
                TensorKind::ConvWeight { inp, k, .. } => inp * k,
                TensorKind::ConvTransposeWeight { out, k, .. } => out * k,
                TensorKind::Bias { fan_in, .. } => fan_in,
                TensorKind::NormWeight { .. } => {
                    p[t.range()].iter_mut().for_each(|v| *v = 1.0);
                    continue;
                }
                TensorKind::NormBias { .. } => continue,
            };
            let bound = 1.0 / (fan_in as f32).sqrt();
            for v in &mut p[t.range()] {
                *v = rng.random_range(-bound..bound);
            }
        }
        p
    }

    /// Converts one tensor from its PyTorch layout (`torch`, row-major over
    /// [`TensorKind::torch_shape`]) into the flat vector.
    pub fn from_torch(slot: &TensorSlot, torch: &[f32], params: &mut [f32]) {
        let dst = &mut params[slot.range()];
        match slot.kind {
            TensorKind::ConvWeight { out, inp, k } => {
                for o in 0..out {
                    for c in 0..inp {
                        for q in 0..k {
                            dst[o * k * inp + q * inp + c] = torch[(o * inp + c) * k + q];
                        }
                    }
                }
            }
            TensorKind::ConvTransposeWeight { inp, out, k } => {
                for c in 0..inp {
                    for o in 0..out {
                        for q in 0..k {
                            dst[o * k * inp + q * inp + c] = torch[(c * out + o) * k + q];
                        }
                    }
                }
            }
            _ => dst.copy_from_slice(torch),
        }
    }

    /// The inverse of [`Layout::from_torch`]: one tensor in its PyTorch layout.
    pub fn to_torch(slot: &TensorSlot, params: &[f32]) -> Vec<f32> {
        let src = &params[slot.range()];
        let mut out_buf = vec![0.0f32; slot.kind.len()];
        match slot.kind {
            TensorKind::ConvWeight { out, inp, k } => {
                for o in 0..out {
                    for c in 0..inp {
                        for q in 0..k {
                            out_buf[(o * inp + c) * k + q] = src[o * k * inp + q * inp + c];
                        }
                    }
                }
            }
            TensorKind::ConvTransposeWeight { inp, out, k } => {
                for c in 0..inp {
                    for o in 0..out {
                        for q in 0..k {
                            out_buf[(c * out + o) * k + q] = src[o * k * inp + q * inp + c];
                        }
                    }
                }
            }
            _ => out_buf.copy_from_slice(src),
        }
        out_buf
    }

    /// Every convolution, in forward order (for FLOP counts).
    pub fn convs(&self) -> Vec<&Conv> {
        let mut v = Vec::new();
        fn push_crb<'a>(v: &mut Vec<&'a Conv>, c: &'a Crb) {
            v.push(&c.block0.conv);
            v.push(&c.block1.conv);
            if let Some(r) = &c.residual {
                v.push(r);
            }
        }
        for l in &self.down {
            push_crb(&mut v, &l.a);
            push_crb(&mut v, &l.b);
            if let Some(d) = &l.down {
                v.push(d);
            }
        }
        for c in &self.mid {
            push_crb(&mut v, c);
        }
        for l in &self.up {
            push_crb(&mut v, &l.a);
            push_crb(&mut v, &l.b);
            v.push(&l.up);
        }
        v.push(&self.final_block.conv);
        v.push(&self.final_conv);
        v
    }

    /// Multiply-add FLOPs (2 per MAC) of one sample's convolutions as the GEMMs run them
    /// (live taps only; transposed ones with their structural zeros).
    pub fn conv_flops(&self) -> f64 {
        self.convs()
            .iter()
            .map(|c| 2.0 * (c.t_out * c.cols() * c.out) as f64)
            .sum()
    }

    /// Multiply-add FLOPs of one sample's FiLM layers.
    pub fn film_flops(&self) -> f64 {
        self.films()
            .iter()
            .map(|l| 2.0 * (l.inp * l.out) as f64)
            .sum()
    }

    /// Every FiLM layer, in forward order.
    pub fn films(&self) -> Vec<&Lin> {
        let mut v = Vec::new();
        for l in &self.down {
            v.push(&l.a.film);
            v.push(&l.b.film);
        }
        for c in &self.mid {
            v.push(&c.film);
        }
        for l in &self.up {
            v.push(&l.a.film);
            v.push(&l.b.film);
        }
        v
    }
}

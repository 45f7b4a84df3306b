//! The U-Net's forward pass with a tape of activations, and its backward pass. Serving and
//! training run this same forward (the server simply never calls [`backward`]), so the trained
//! weights are served exactly as they were trained.

use crate::embed::sinusoidal;

use super::arch::UnetArchitecture;
use super::layout::{Conv, ConvBlock, Crb, Layout};
use super::ops::{
    conv_backward, conv_forward, film_backward, film_forward, gn_mish_backward, gn_mish_forward,
    lin_backward, lin_forward, mish_into, mul_mish_grad,
};

/// The diffusion timestep(s) of a forward call.
#[derive(Debug, Clone, Copy)]
pub enum Timesteps<'a> {
    /// One τ for every sample (the sampler's calls): the step embedding is computed once, and
    /// with no global condition the FiLM terms too.
    Shared(usize),
    /// One τ per sample (training batches).
    PerSample(&'a [usize]),
}

fn buf(n: usize) -> Vec<f32> {
    vec![0.0; n]
}

/// Activations of one convolution: its im2col input and its output.
#[derive(Debug, Default)]
struct ConvTape {
    cols: Vec<f32>,
    y: Vec<f32>,
}

/// The columns a convolution's backward reads: its im2col buffer, or for a 1×1 convolution
/// (which skips im2col) its input.
fn cols_of<'a>(c: &Conv, cols: &'a [f32], x: &'a [f32]) -> &'a [f32] {
    if c.is_pointwise() { x } else { cols }
}

/// An im2col buffer for `c` (empty for a 1×1 convolution, which reads its input directly).
fn cols_buf(c: &Conv, cap: usize) -> Vec<f32> {
    if c.is_pointwise() {
        Vec::new()
    } else {
        buf(cap * c.t_out * c.cols())
    }
}

impl ConvTape {
    fn new(c: &Conv, cap: usize) -> Self {
        Self {
            cols: cols_buf(c, cap),
            y: buf(cap * c.t_out * c.out),
        }
    }
}

/// Activations of conv → GroupNorm → Mish.
#[derive(Debug, Default)]
struct BlockTape {
    cols: Vec<f32>,
    /// Convolution output (samples·t × c).
    c: Vec<f32>,
    mean: Vec<f32>,
    rstd: Vec<f32>,
    /// GroupNorm + affine output, the Mish input.
    pre: Vec<f32>,
    /// Mish output (for a residual block's second block: plus the skip path).
    out: Vec<f32>,
}

impl BlockTape {
    fn new(b: &ConvBlock, cap: usize, groups: usize) -> Self {
        let n = cap * b.conv.t_out * b.conv.out;
        Self {
            cols: cols_buf(&b.conv, cap),
            c: buf(n),
            mean: buf(cap * groups),
            rstd: buf(cap * groups),
            pre: buf(n),
            out: buf(n),
        }
    }

    #[allow(clippy::too_many_arguments)]
    fn forward(
        &mut self,
        b: &ConvBlock,
        p: &[f32],
        x: &[f32],
        samples: usize,
        groups: usize,
        coef: &mut [f32],
        keep: bool,
    ) {
        conv_forward(&b.conv, p, x, samples, &mut self.cols, &mut self.c);
        gn_mish_forward(
            &b.norm,
            p,
            &self.c,
            samples,
            b.conv.t_out,
            groups,
            &mut self.mean,
            &mut self.rstd,
            keep.then_some(&mut self.pre[..]),
            &mut self.out,
            coef,
        );
    }

    /// From `dout` (w.r.t. the Mish output) to the block input's gradient `dx` (if wanted);
    /// `x` is the block's input.
    #[allow(clippy::too_many_arguments)]
    fn backward(
        &self,
        b: &ConvBlock,
        p: &[f32],
        x: &[f32],
        samples: usize,
        groups: usize,
        dout: &[f32],
        grads: &mut [f32],
        s: &mut Scratch,
        dx: Option<(&mut [f32], bool)>,
    ) {
        gn_mish_backward(
            &b.norm,
            p,
            &self.c,
            &self.pre,
            &self.mean,
            &self.rstd,
            dout,
            samples,
            b.conv.t_out,
            groups,
            grads,
            &mut s.dc,
        );
        conv_backward(
            &b.conv,
            p,
            cols_of(&b.conv, &self.cols, x),
            &s.dc,
            samples,
            grads,
            &mut s.dcols,
            dx,
        );
    }
}

/// What every residual block of a forward call reads besides its input: Mish(g) (film rows ×
/// global_dim; one row shared by all samples when `film_rows` = 1), and whether to keep the
/// activations only a backward pass needs.
#[derive(Debug, Clone, Copy)]
struct GlobalFeature<'a> {
    gmish: &'a [f32],
    film_rows: usize,
    keep: bool,
}

/// Activations of one conditional residual block.
#[derive(Debug, Default)]
struct CrbTape {
    b0: BlockTape,
    /// FiLM embedding rows [scale | bias] (film rows × width).
    emb: Vec<f32>,
    /// FiLM output, the second block's input.
    f: Vec<f32>,
    /// Second block; its `out` is the block's output (skip path added).
    b1: BlockTape,
    res: Option<ConvTape>,
}

impl CrbTape {
    fn new(c: &Crb, cap: usize, groups: usize) -> Self {
        Self {
            b0: BlockTape::new(&c.block0, cap, groups),
            emb: buf(cap * c.film.out),
            f: buf(cap * c.t * c.out),
            b1: BlockTape::new(&c.block1, cap, groups),
            res: c.residual.as_ref().map(|r| ConvTape::new(r, cap)),
        }
    }

    fn out(&self) -> &[f32] {
        &self.b1.out
    }

    #[allow(clippy::too_many_arguments)]
    fn forward(
        &mut self,
        c: &Crb,
        arch: &UnetArchitecture,
        p: &[f32],
        x: &[f32],
        samples: usize,
        gf: &GlobalFeature<'_>,
        coef: &mut [f32],
    ) {
        let (g, film_rows) = (arch.n_groups, gf.film_rows);
        self.b0.forward(&c.block0, p, x, samples, g, coef, gf.keep);
        lin_forward(&c.film, p, gf.gmish, film_rows, &mut self.emb);
        film_forward(
            &self.b0.out,
            &self.emb,
            samples,
            c.t,
            c.out,
            arch.film_scale,
            film_rows == 1,
            &mut self.f,
        );
        self.b1
            .forward(&c.block1, p, &self.f, samples, g, coef, gf.keep);
        let n = samples * c.t * c.out;
        match (&c.residual, &mut self.res) {
            (Some(rc), Some(rt)) => {
                conv_forward(rc, p, x, samples, &mut rt.cols, &mut rt.y);
                for (o, r) in self.b1.out[..n].iter_mut().zip(&rt.y[..n]) {
                    *o += *r;
                }
            }
            _ => {
                for (o, r) in self.b1.out[..n].iter_mut().zip(&x[..n]) {
                    *o += *r;
                }
            }
        }
    }

    /// From `dout` (w.r.t. the block's output) to `dx` (w.r.t. its input `x`, overwritten) if
    /// wanted; adds the FiLM input gradient into `dgmish`.
    #[allow(clippy::too_many_arguments)]
    fn backward(
        &self,
        c: &Crb,
        arch: &UnetArchitecture,
        p: &[f32],
        x: &[f32],
        samples: usize,
        gmish: &[f32],
        dout: &[f32],
        mut dx: Option<&mut [f32]>,
        grads: &mut [f32],
        dgmish: &mut [f32],
        s: &mut Scratch,
    ) {
        let g = arch.n_groups;
        let n_out = samples * c.t * c.out;
        // Skip path first: it initialises dx.
        match (&c.residual, &self.res) {
            (Some(rc), Some(rt)) => conv_backward(
                rc,
                p,
                cols_of(rc, &rt.cols, x),
                dout,
                samples,
                grads,
                &mut s.dcols,
                dx.as_deref_mut().map(|d| (d, false)),
            ),
            _ => {
                if let Some(d) = dx.as_deref_mut() {
                    d[..n_out].copy_from_slice(&dout[..n_out]);
                }
            }
        }
        // Second block: dout → df.
        let mut df = std::mem::take(&mut s.df);
        self.b1.backward(
            &c.block1,
            p,
            &self.f,
            samples,
            g,
            dout,
            grads,
            s,
            Some((&mut df, false)),
        );
        // FiLM: df → dh0 (in s.dh) and the embedding's gradient.
        let mut dh = std::mem::take(&mut s.dh);
        film_backward(
            &self.b0.out,
            &self.emb,
            &df,
            samples,
            c.t,
            c.out,
            arch.film_scale,
            &mut dh,
            &mut s.demb,
        );
        lin_backward(
            &c.film,
            p,
            gmish,
            &s.demb,
            samples,
            grads,
            Some((dgmish, true)),
        );
        // First block: dh0 → dx (added to the skip path's share).
        self.b0.backward(
            &c.block0,
            p,
            x,
            samples,
            g,
            &dh,
            grads,
            s,
            dx.map(|d| (d, true)),
        );
        s.df = df;
        s.dh = dh;
    }
}

#[derive(Debug, Default)]
struct DownTape {
    a: CrbTape,
    b: CrbTape,
    down: Option<ConvTape>,
}

impl DownTape {
    fn out(&self) -> &[f32] {
        match &self.down {
            Some(d) => &d.y,
            None => self.b.out(),
        }
    }
}

#[derive(Debug, Default)]
struct UpTape {
    /// [path | skip] channels per row.
    cat: Vec<f32>,
    a: CrbTape,
    b: CrbTape,
    up: ConvTape,
}

/// Backward scratch, sized for the largest layer (allocated on the first backward).
#[derive(Debug, Default)]
struct Scratch {
    dc: Vec<f32>,
    dcols: Vec<f32>,
    df: Vec<f32>,
    dh: Vec<f32>,
    demb: Vec<f32>,
    /// Gradients flowing between modules (ping-pong) and the concatenation's.
    g0: Vec<f32>,
    g1: Vec<f32>,
    gcat: Vec<f32>,
    /// Skip gradients per down level (empty when the level's skip is unused).
    dskip: Vec<Vec<f32>>,
    dgmish: Vec<f32>,
    dgfeat: Vec<f32>,
    ds1: Vec<f32>,
}

/// Activations of one forward call of up to `capacity` samples, plus backward scratch.
#[derive(Debug)]
pub struct Tape {
    capacity: usize,
    samples: usize,
    /// Whether the last forward kept what a backward pass reads (training forwards only).
    keep: bool,
    film_rows: usize,
    enc_rows: usize,
    temb: Vec<f32>,
    s1: Vec<f32>,
    s1a: Vec<f32>,
    enc: Vec<f32>,
    gfeat: Vec<f32>,
    gmish: Vec<f32>,
    /// 2π f_k of the condition's Fourier features (empty without them).
    omegas: Vec<f32>,
    down: Vec<DownTape>,
    mid: Vec<CrbTape>,
    up: Vec<UpTape>,
    fin: BlockTape,
    fin_conv: ConvTape,
    /// The network input of the last forward (samples × x_dim): the first block's input, which
    /// its backward reads.
    input: Vec<f32>,
    coef: Vec<f32>,
    scratch: Scratch,
}

impl Tape {
    /// Buffers for calls of up to `capacity` samples (plan rows).
    pub fn new(arch: &UnetArchitecture, lay: &Layout, capacity: usize) -> Self {
        let cap = capacity.max(1);
        let g = arch.n_groups;
        let e = arch.time_embed_dim;
        let gd = arch.global_dim();
        let max_c = arch
            .down_dims
            .iter()
            .copied()
            .max()
            .unwrap_or(1)
            .max(arch.transition_dim);
        Self {
            capacity: cap,
            samples: 0,
            keep: false,
            film_rows: 0,
            enc_rows: 0,
            temb: buf(cap * e),
            s1: buf(cap * 4 * e),
            s1a: buf(cap * 4 * e),
            enc: buf(cap * e),
            gfeat: buf(cap * gd),
            gmish: buf(cap * gd),
            omegas: arch
                .cond_fourier
                .as_ref()
                .map_or_else(Vec::new, |f| f.angular_frequencies()),
            down: lay
                .down
                .iter()
                .map(|l| DownTape {
                    a: CrbTape::new(&l.a, cap, g),
                    b: CrbTape::new(&l.b, cap, g),
                    down: l.down.as_ref().map(|d| ConvTape::new(d, cap)),
                })
                .collect(),
            mid: lay.mid.iter().map(|c| CrbTape::new(c, cap, g)).collect(),
            up: lay
                .up
                .iter()
                .map(|l| UpTape {
                    cat: buf(cap * l.a.t * (l.path + l.skip)),
                    a: CrbTape::new(&l.a, cap, g),
                    b: CrbTape::new(&l.b, cap, g),
                    up: ConvTape::new(&l.up, cap),
                })
                .collect(),
            fin: BlockTape::new(&lay.final_block, cap, g),
            fin_conv: ConvTape::new(&lay.final_conv, cap),
            input: buf(cap * arch.x_dim()),
            coef: buf(4 * 2 * max_c.max(1)),
            scratch: Scratch::default(),
        }
    }

    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// ε̂ of the last [`forward`]: samples × x_dim.
    pub fn output(&self) -> &[f32] {
        &self.fin_conv.y
    }

    fn ensure_scratch(&mut self, arch: &UnetArchitecture, lay: &Layout) {
        if !self.scratch.g0.is_empty() {
            return;
        }
        let cap = self.capacity;
        let convs = lay.convs();
        let max_cols = convs.iter().map(|c| c.t_out * c.cols()).max().unwrap_or(1);
        let max_act = convs
            .iter()
            .map(|c| c.t_out * c.out.max(c.inp) * 2)
            .chain(convs.iter().map(|c| c.t_in * c.inp))
            .max()
            .unwrap_or(1);
        let max_film = lay.films().iter().map(|l| l.out).max().unwrap_or(1);
        let gd = arch.global_dim();
        let e = arch.time_embed_dim;
        let mut dskip = vec![Vec::new(); lay.down.len()];
        for u in &lay.up {
            dskip[u.skip_level] = buf(cap * u.a.t * u.skip);
        }
        self.scratch = Scratch {
            dc: buf(cap * max_act),
            dcols: buf(cap * max_cols),
            df: buf(cap * max_act),
            dh: buf(cap * max_act),
            demb: buf(cap * max_film),
            g0: buf(cap * max_act),
            g1: buf(cap * max_act),
            gcat: buf(cap * max_act),
            dskip,
            dgmish: buf(cap * gd),
            dgfeat: buf(cap * gd),
            ds1: buf(cap * 4 * e),
        };
    }
}

/// Forward pass of `samples` plan rows `x` (samples × x_dim, time-major: rows of the
/// (samples·horizon) × transition_dim activation) with conditions `cond` (samples × cond_dim);
/// ε̂ in [`Tape::output`]. `samples` ≤ the tape's capacity.
#[allow(clippy::too_many_arguments)]
pub fn forward(
    arch: &UnetArchitecture,
    lay: &Layout,
    p: &[f32],
    tape: &mut Tape,
    samples: usize,
    x: &[f32],
    cond: &[f32],
    ts: Timesteps<'_>,
) {
    assert!(
        samples <= tape.capacity,
        "forward of {samples} samples on a tape of {}",
        tape.capacity
    );
    let (e, gd, cd) = (arch.time_embed_dim, arch.global_dim(), arch.cond_dim);
    let enc_rows = match ts {
        Timesteps::Shared(tau) => {
            sinusoidal(tau, &mut tape.temb[..e]);
            1
        }
        Timesteps::PerSample(taus) => {
            for (row, &tau) in tape.temb.chunks_exact_mut(e).zip(&taus[..samples]) {
                sinusoidal(tau, row);
            }
            samples
        }
    };
    lin_forward(&lay.step1, p, &tape.temb, enc_rows, &mut tape.s1);
    mish_into(&tape.s1[..enc_rows * 4 * e], &mut tape.s1a);
    lin_forward(&lay.step2, p, &tape.s1a, enc_rows, &mut tape.enc);
    let film_rows = if enc_rows == 1 && cd == 0 { 1 } else { samples };
    for r in 0..film_rows {
        let src = if enc_rows == 1 { 0 } else { r };
        let row = &mut tape.gfeat[r * gd..(r + 1) * gd];
        let c = &cond[r * cd..(r + 1) * cd];
        row[..e].copy_from_slice(&tape.enc[src * e..(src + 1) * e]);
        row[e..e + cd].copy_from_slice(c);
        if let Some(f) = &arch.cond_fourier {
            f.features_into(c, &tape.omegas, &mut row[e + cd..]);
        }
    }
    mish_into(&tape.gfeat[..film_rows * gd], &mut tape.gmish);
    // Only a training forward (per-sample timesteps) is ever followed by a backward pass, which
    // reads the network input and the activations marked `keep`.
    let keep = matches!(ts, Timesteps::PerSample(_));
    if keep {
        tape.input[..samples * arch.x_dim()].copy_from_slice(&x[..samples * arch.x_dim()]);
    }
    tape.samples = samples;
    tape.keep = keep;
    tape.film_rows = film_rows;
    tape.enc_rows = enc_rows;

    let gf = GlobalFeature {
        gmish: &tape.gmish,
        film_rows,
        keep,
    };
    let coef = &mut tape.coef;
    for i in 0..lay.down.len() {
        let (prev, rest) = tape.down.split_at_mut(i);
        let input: &[f32] = if i == 0 { x } else { prev[i - 1].out() };
        let (l, t) = (&lay.down[i], &mut rest[0]);
        t.a.forward(&l.a, arch, p, input, samples, &gf, coef);
        t.b.forward(&l.b, arch, p, t.a.out(), samples, &gf, coef);
        if let (Some(dc), Some(dt)) = (&l.down, &mut t.down) {
            conv_forward(dc, p, t.b.out(), samples, &mut dt.cols, &mut dt.y);
        }
    }
    let (m0, m1) = tape.mid.split_at_mut(1);
    let last = tape.down.len() - 1;
    m0[0].forward(
        &lay.mid[0],
        arch,
        p,
        tape.down[last].out(),
        samples,
        &gf,
        coef,
    );
    m1[0].forward(&lay.mid[1], arch, p, m0[0].out(), samples, &gf, coef);
    for j in 0..lay.up.len() {
        let (prev, rest) = tape.up.split_at_mut(j);
        let path: &[f32] = if j == 0 {
            m1[0].out()
        } else {
            &prev[j - 1].up.y
        };
        let (l, t) = (&lay.up[j], &mut rest[0]);
        let skip = tape.down[l.skip_level].b.out();
        let rows = samples * l.a.t;
        let w = l.path + l.skip;
        for r in 0..rows {
            let dst = &mut t.cat[r * w..(r + 1) * w];
            dst[..l.path].copy_from_slice(&path[r * l.path..(r + 1) * l.path]);
            dst[l.path..].copy_from_slice(&skip[r * l.skip..(r + 1) * l.skip]);
        }
        t.a.forward(&l.a, arch, p, &t.cat, samples, &gf, coef);
        t.b.forward(&l.b, arch, p, t.a.out(), samples, &gf, coef);
        conv_forward(&l.up, p, t.b.out(), samples, &mut t.up.cols, &mut t.up.y);
    }
    let top: &[f32] = match tape.up.last() {
        Some(u) => &u.up.y,
        None => m1[0].out(),
    };
    tape.fin
        .forward(&lay.final_block, p, top, samples, arch.n_groups, coef, keep);
    conv_forward(
        &lay.final_conv,
        p,
        &tape.fin.out,
        samples,
        &mut tape.fin_conv.cols,
        &mut tape.fin_conv.y,
    );
}

/// Backprop of the last [`forward`] (which must have used [`Timesteps::PerSample`]) with output
/// gradient `dy` (samples × x_dim) into `grads` (the flat layout, overwritten).
pub fn backward(
    arch: &UnetArchitecture,
    lay: &Layout,
    p: &[f32],
    tape: &mut Tape,
    dy: &[f32],
    grads: &mut [f32],
) {
    let samples = tape.samples;
    assert!(
        tape.keep && tape.film_rows == samples,
        "backward needs a forward with per-sample timesteps"
    );
    tape.ensure_scratch(arch, lay);
    let mut s = std::mem::take(&mut tape.scratch);
    let (e, gd) = (arch.time_embed_dim, arch.global_dim());
    s.dgmish[..samples * gd].iter_mut().for_each(|v| *v = 0.0);
    let g = arch.n_groups;
    let gm = &tape.gmish;
    let mut cur = std::mem::take(&mut s.g0);
    let mut next = std::mem::take(&mut s.g1);
    let mut dgm = std::mem::take(&mut s.dgmish);

    // Final 1×1 conv, then the final conv block: dy → cur (w.r.t. the last up level's output).
    conv_backward(
        &lay.final_conv,
        p,
        cols_of(&lay.final_conv, &tape.fin_conv.cols, &tape.fin.out),
        dy,
        samples,
        grads,
        &mut s.dcols,
        Some((&mut next, false)),
    );
    let top: &[f32] = match tape.up.last() {
        Some(u) => &u.up.y,
        None => tape.mid[1].out(),
    };
    tape.fin.backward(
        &lay.final_block,
        p,
        top,
        samples,
        g,
        &next,
        grads,
        &mut s,
        Some((&mut cur, false)),
    );

    let mut gcat = std::mem::take(&mut s.gcat);
    for j in (0..lay.up.len()).rev() {
        let (l, t) = (&lay.up[j], &tape.up[j]);
        conv_backward(
            &l.up,
            p,
            &t.up.cols,
            &cur,
            samples,
            grads,
            &mut s.dcols,
            Some((&mut next, false)),
        );
        t.b.backward(
            &l.b,
            arch,
            p,
            t.a.out(),
            samples,
            gm,
            &next,
            Some(&mut cur),
            grads,
            &mut dgm,
            &mut s,
        );
        t.a.backward(
            &l.a,
            arch,
            p,
            &t.cat,
            samples,
            gm,
            &cur,
            Some(&mut gcat),
            grads,
            &mut dgm,
            &mut s,
        );
        let w = l.path + l.skip;
        let dskip = &mut s.dskip[l.skip_level];
        for r in 0..samples * l.a.t {
            let src = &gcat[r * w..(r + 1) * w];
            cur[r * l.path..(r + 1) * l.path].copy_from_slice(&src[..l.path]);
            dskip[r * l.skip..(r + 1) * l.skip].copy_from_slice(&src[l.path..]);
        }
    }
    s.gcat = gcat;
    let (m0, m1) = (&tape.mid[0], &tape.mid[1]);
    let last = tape.down.len() - 1;
    m1.backward(
        &lay.mid[1],
        arch,
        p,
        m0.out(),
        samples,
        gm,
        &cur,
        Some(&mut next),
        grads,
        &mut dgm,
        &mut s,
    );
    m0.backward(
        &lay.mid[0],
        arch,
        p,
        tape.down[last].out(),
        samples,
        gm,
        &next,
        Some(&mut cur),
        grads,
        &mut dgm,
        &mut s,
    );
    for i in (0..lay.down.len()).rev() {
        let (l, t) = (&lay.down[i], &tape.down[i]);
        // cur: gradient w.r.t. this level's output (after the downsampling, if any).
        if let (Some(dc), Some(dt)) = (&l.down, &t.down) {
            conv_backward(
                dc,
                p,
                &dt.cols,
                &cur,
                samples,
                grads,
                &mut s.dcols,
                Some((&mut next, false)),
            );
            std::mem::swap(&mut cur, &mut next);
        }
        let n = samples * l.b.t * l.b.out;
        let dskip = &s.dskip[i];
        if !dskip.is_empty() {
            for (c, d) in cur[..n].iter_mut().zip(&dskip[..n]) {
                *c += *d;
            }
        }
        t.b.backward(
            &l.b,
            arch,
            p,
            t.a.out(),
            samples,
            gm,
            &cur,
            Some(&mut next),
            grads,
            &mut dgm,
            &mut s,
        );
        let dx = if i > 0 { Some(&mut cur[..]) } else { None };
        let input: &[f32] = if i > 0 {
            tape.down[i - 1].out()
        } else {
            &tape.input
        };
        t.a.backward(
            &l.a, arch, p, input, samples, gm, &next, dx, grads, &mut dgm, &mut s,
        );
    }

    // Global feature → step encoder (the condition part of g has no parameters behind it).
    let dgf = &mut s.dgfeat[..samples * gd];
    dgf.copy_from_slice(&dgm[..samples * gd]);
    mul_mish_grad(&tape.gfeat[..samples * gd], dgf);
    let denc = &mut next[..samples * e];
    for (r, row) in denc.chunks_exact_mut(e).enumerate() {
        row.copy_from_slice(&dgf[r * gd..r * gd + e]);
    }
    lin_backward(
        &lay.step2,
        p,
        &tape.s1a,
        denc,
        samples,
        grads,
        Some((&mut s.ds1, false)),
    );
    mul_mish_grad(&tape.s1[..samples * 4 * e], &mut s.ds1[..samples * 4 * e]);
    lin_backward(&lay.step1, p, &tape.temb, &s.ds1, samples, grads, None);

    s.g0 = cur;
    s.g1 = next;
    s.dgmish = dgm;
    tape.scratch = s;
}

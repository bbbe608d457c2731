"""``shapespace models download``: the ICT-FaceKit files the default models are built from.

Every file a build from a clone reads is pinned in :data:`FILES` by path,
size and SHA-256 at upstream commit :data:`COMMIT` (161 files, 405 MB): the
licence, the neutral head ``generic_neutral_mesh.obj``, ``vertex_indices.json``,
the material file, all 100 ``identityNNN.obj`` and all 57 expression OBJs,
so ``models download`` builds the same ``ict-global`` (30 components) and
``ict-local`` as ``models build --from`` a clone at that commit.

Files are fetched from ``BASE/<path>`` (``BASE`` defaults to upstream's raw
files at :data:`COMMIT`), into ``<store>/sources/ict-facekit/`` in upstream's
layout. Each file is streamed into ``<file>.part`` (an interrupted download
resumes there with an HTTP ``Range`` request; a server that ignores ``Range``
sends the whole file again), checked against its SHA-256, and only then
renamed into place; a mismatch removes the part file and raises a one-line
error. A network error is one line saying what to do instead
(:data:`OFFLINE_HINT`), and a first download that fails leaves no empty folders.

``python -m shapespace.store.download CLONE`` prints the entries of a clone's
files in :data:`FILES`' format (to pin another commit).
"""
from __future__ import annotations

import hashlib
import http.client
import os
import re
import sys
import urllib.error
import urllib.request
from pathlib import Path

from ..errors import ShapespaceError, one_line
from .build import DOWNLOADED
from .catalog import sources_folder

__all__ = ["COMMIT", "UPSTREAM", "DEFAULT_URL", "OFFLINE_HINT", "FILES", "TOTAL_BYTES", "download_source",
           "bytes_here", "manifest_entries"]

#: upstream ICT-FaceKit commit the hashes belong to (``../shared/data/ict-facekit/UPSTREAM_FILES.tsv``)
COMMIT = "da5f95a607f5e6b37755b38d3385d7f2853732e5"
#: upstream's repository
UPSTREAM = "https://github.com/ICT-VGL/ICT-FaceKit"
#: where the files are fetched from by default: upstream's raw files at :data:`COMMIT`
DEFAULT_URL = f"https://raw.githubusercontent.com/ICT-VGL/ICT-FaceKit/{COMMIT}"
#: what a network error tells the user to do instead
OFFLINE_HINT = (f"give a mirror with --url URL, or clone {UPSTREAM} at commit {COMMIT} and run "
                "'shapespace models build --from CLONE'")

#: path under BASE, size in bytes and SHA-256 of each pinned file, one per line (from a full clone at COMMIT)
_PINNED = """\
LICENSE 1096 b20a78d8fc51657e14f3e00c8abb538d786ad00aa63210328c22565e583167e1
FaceXModel/generic_neutral_mesh.obj 2555599 eedbc2576d8e5ea57f55255b8f98263213a1efb5431d8bfceed1d7aef10271f9
FaceXModel/vertex_indices.json 164052 4f9b35306299980dd46bee4a6b79bb95dfae1953693b74b35a64f7febfd081a5
FaceXModel/ICTFaceModelMaterial.mtl 1391 9c2c6daf384a2d1f5536d330339a897a312f57d89587b9be31bec7fe7b37c297
FaceXModel/identity000.obj 2559425 918160cf82d541336b4c367cf93199c9827832bde02511b8fbdf9019d6f1a773
FaceXModel/identity001.obj 2558978 325115059deb6691cb2d55da07ae38bb08ce36e4ea146982f294a17513155b3b
FaceXModel/identity002.obj 2559778 e140e8305cd5232def3b94331d08450a13f312e525130fca8eeaa653231decc3
FaceXModel/identity003.obj 2559601 be3481a6bed8953a6d9dd7f811a04bc6d2ab94d1bd76ecfaa6d4cae87a450f9d
FaceXModel/identity004.obj 2559142 a2f411cc763e881cff250eb23c04fe8375b63a05a7dfa0492422e3b943e8a01d
FaceXModel/identity005.obj 2559787 274178eb33e33c555e6024535a51a62ee50050abd4f7014bbc7a4dc90a638c65
FaceXModel/identity006.obj 2559268 c9ae0426ab88b49065c852148f7bcff8cb09253fbee068b78955bd76c19a3e0f
FaceXModel/identity007.obj 2559156 ba38037151277b94e2b6b9b9800275d92d2c0aa8d61057b0718c9d7b90fffc44
FaceXModel/identity008.obj 2559269 b03543b783a15c1d28c5a384cd93657eda915227756780f682bc7370cd94ce1d
FaceXModel/identity009.obj 2558646 0cbb5ca5db9c61fa91df8d1c04b9b383b40d797032ca3f5a28a234d495e31b54
FaceXModel/identity010.obj 2559280 7bd1c31b76428cfb4bf29a2ac38bc2711d8c254aec25bba7ebd7a9b7dc81ebc7
FaceXModel/identity011.obj 2559530 68684bafa7e460ce7dd69c618a260143e6ecfa1254d0d49ec40202092a4b05f3
FaceXModel/identity012.obj 2559442 b899f17f8727b903b36f9a879ec95427c4df93d415956a211745bf44ed2be2dd
FaceXModel/identity013.obj 2559747 57a17eb9945a21c0a869dca4401964742c8d47e512d680fef94447aff826abc3
FaceXModel/identity014.obj 2559520 8a1a490f6e695c9116b820a95137823282415fb20bb0362725bedf0a1c2d8bd3
FaceXModel/identity015.obj 2559388 9f3da084848efabf5b898f72d3006db7442497a560185483358a8d4aefb8ac2d
FaceXModel/identity016.obj 2559604 184d17ffd35e7796777bf6008e0f904810e3781b46b37f37f9a550f1969c2525
FaceXModel/identity017.obj 2559398 5b55b7a104f561d5df44a9d0249f21bcf80890dd59666d777c2db9eccd128759
FaceXModel/identity018.obj 2559320 8ae8dd9cb5c7173f49643974420261f10f0437a7636531a50c2ae9a2badaf9a3
FaceXModel/identity019.obj 2559500 a22d531cddb3a0aaed12e6feddf45993f73545253d35642300dc4eca6438117a
FaceXModel/identity020.obj 2558496 3cabf614779ef2e625dfd4323a8db70a174e80e20aa083cd4cd3310503a66f1d
FaceXModel/identity021.obj 2559513 9ab18156977d76b6651868c68ddf5e3da529678606c9cc451cefe1bbc29cd4e5
FaceXModel/identity022.obj 2559136 6d6d1fb2c7af1d8bf14b65c2f60aa3312b3c6ad5c5315218559f3f9dd16f4f73
FaceXModel/identity023.obj 2559425 8b0e809b2b07c36eefaf5a4e6be9efed0ac0e3a8d1cc84130f112e12b188b457
FaceXModel/identity024.obj 2559557 23f6b0c1ffa4395aae606a199aa29be6b10800e46fd05c804b5a79fd87f718ff
FaceXModel/identity025.obj 2558955 93089be89ad88e7fe701dad51b07ecfa7eddfa81afaf13e27976bf97cc43a000
FaceXModel/identity026.obj 2559520 66c02f3e68e7e298b5e0938003df67a804bf0b153342acaa9ec19e63a7043896
FaceXModel/identity027.obj 2559452 d652ae8402706cd0eafa78b3745dea8435c496ca8585fe7300718e992b8fe690
FaceXModel/identity028.obj 2558839 9857adc057878d3d6f54a058e373a4ce471f77ccd49497008e2700c9d89e3d98
FaceXModel/identity029.obj 2559532 cf5c15dcf37e3d8973be8c86696894d1a8f902ba80cca28d3fda5cff87a70f09
FaceXModel/identity030.obj 2559442 ed70813c94cbbbf57b417016c760f2da44406da63d2b4bbbf8eb55711478c75c
FaceXModel/identity031.obj 2559664 c45f199b1e6dca582513863acb625ed1e2b61b5646098cc29d042db071e57ef2
FaceXModel/identity032.obj 2559436 b15d9d537ac8bf0408f321dc16fdd825fb1f52eb771e0d5201f75c02c94301c6
FaceXModel/identity033.obj 2558789 3dec9b7de7830d43eb7e7239469c07b0d02a7a61614565ae880182411a3931fb
FaceXModel/identity034.obj 2559442 bdef7f09c2bd200e026eeaceec519683033d6967ec831e0f32a1d1fcadd47ae1
FaceXModel/identity035.obj 2559549 f3ada8ae8bc42a604835d3752d6ac7d30d71652ea459560f9b8e528ae1e611df
FaceXModel/identity036.obj 2559401 e18ae8cfc06d376584f9b12fc2dd6535f3784c37128b66ae49ec0bdc53babfa6
FaceXModel/identity037.obj 2558790 e2a78ab5ea24dc03a2369e86086afca681373e7a33e84490a63749f54aae8f5f
FaceXModel/identity038.obj 2559709 37080e0e0aef74921514d4fe6e4d9054fd49b317ab328bfed9ecf4452c8d39ab
FaceXModel/identity039.obj 2559527 bc1e7dc17ea65e0acd7cec7a54c4fb16fbd1a15982c5eda853d4a409850da3b5
FaceXModel/identity040.obj 2559255 904a520b80658b1a58605109d2a1a0ec765e326afa63a6b57ccdb7b37178fdeb
FaceXModel/identity041.obj 2559423 b38ac35811e8ce84b517bbcc6769754004adae0207f25067c111f290a5f3283e
FaceXModel/identity042.obj 2559565 19f9dcb5fdc1a29da1f61a86c00b2e5d29b6649d13bfe88ec9d737424b464cda
FaceXModel/identity043.obj 2558955 65fbc36dfb2a3ebe9a77d2f895d0342e8537a9d8c61d202c3feef27d442c995c
FaceXModel/identity044.obj 2559590 d1f69e1a428a9d68a536e53b65fc62db14f70feaadf2dd1374949a2e728aa543
FaceXModel/identity045.obj 2559212 322357988af125bcf58141e4a90a3c1a475c0271013a2326e6ad610188415d2d
FaceXModel/identity046.obj 2559286 694d4f4d4f4700f7e2c97cdc26f343259298328434943664f33616c699d93bc7
FaceXModel/identity047.obj 2559570 1c7e6758628334115ceca708def3151e4e7d0a7641d67579d939c0d71b99aa92
FaceXModel/identity048.obj 2559570 a75dcc8e295d06ef9df565dc1acb4bf6e0829963d552c9138587b141c8514958
FaceXModel/identity049.obj 2559256 bd7238c27895a311f2b743535b3026d911a65039a858de89cc76f1922cabf21a
FaceXModel/identity050.obj 2559437 8549f4a4a884cce460605acc2e1b0b3273759f38ae79eeb5712e4c14fe9e959f
FaceXModel/identity051.obj 2559068 82dc080a3e3db45e916425305e9b4394046c4c4473f0bab7871720a69084a08e
FaceXModel/identity052.obj 2559265 fbab456a6d5e24f9c51a5fb184775af67a39b5795588aef32dc486b1199d1a78
FaceXModel/identity053.obj 2559092 3b43055487765ffbf6382bbcbe4715ce67e318fab131365fb300b9253426f174
FaceXModel/identity054.obj 2559381 f3ca0b1e431571cf42f66ccfd214f9a7da7d202ca3543c762ce71be3f1a09ac1
FaceXModel/identity055.obj 2559534 2541899c09da268e71a6f016b549e61ca24d2f4155d118b523b0556ec9102b86
FaceXModel/identity056.obj 2559431 f2efa2690a737fe4ea1e722dc0c2dfe0befbbf847a0feba37bc8c364ae1cf11c
FaceXModel/identity057.obj 2559718 054ce6afa96c165b738c83e3a06beb21b8dd6cb2df6a3c110627878b09ff006c
FaceXModel/identity058.obj 2558868 d6c74d031636be8474e1ec2476095df688618e805cc4a561f08dd771761f0620
FaceXModel/identity059.obj 2559547 9c1686ae731f54d4935a231e411fc1e42d118024bf9a66806586df4ffa8cf17e
FaceXModel/identity060.obj 2559065 636639e54c07651bd47d9f5835204c7416f04c06272620cfda388225ce4acf95
FaceXModel/identity061.obj 2559424 be397c552e36997db58de5201f7eafee4e2727b010e34e200e721ff99d42f91f
FaceXModel/identity062.obj 2559542 19fcb3c4fcf199fdea44a88c1785c5c319242e0a5b0440e7bf9633473dec888f
FaceXModel/identity063.obj 2559675 cea787322714ae932330808d377bf65d5f4da7346a4727767e5f6c0461a84a87
FaceXModel/identity064.obj 2559381 af88254d5c5787c63b9a69310c7cad1ed9bf9205411652e4aea785b7ea82b7ae
FaceXModel/identity065.obj 2559045 8f3ba630ce276a87c65c6302cecd9352a57e80a24240be2786464384e39babbe
FaceXModel/identity066.obj 2559575 010a5fc1bd8e5b3cc9631a6233fb7019edfb5390f8216bddda04b62cf7977046
FaceXModel/identity067.obj 2559139 e9e831aacd500e9d0761b51e4d32ed5b82c75219006e62d8b7f7f566ebe66927
FaceXModel/identity068.obj 2559758 d5a2214066683dc2140e277b8d6089814f1a80b6dbf8a7c6f9792c34d709fed7
FaceXModel/identity069.obj 2559329 419c78440217fc4b2c0f130718536f2c1ef4ffc4710e4fa7367a680bbf78ed19
FaceXModel/identity070.obj 2559575 d04d9686c1c69754d9c0e7bc09acf720b93e9496daf5502aacdae12442d88329
FaceXModel/identity071.obj 2558968 42a5429e4e780550067662273284aa42fb17fd8be47b1abf8b6039e50202e5e7
FaceXModel/identity072.obj 2559318 3f60cf1c31d8fa72f5fe6e1e4bf52862a18b851ab1538a4c925b6d38cf91a2ed
FaceXModel/identity073.obj 2558876 916087dc9a8e28f19170f826b8071f5b2baa3ec8ba468a42f0880e6ed4427ba5
FaceXModel/identity074.obj 2559297 c8120bc13eb35de329c2d0c206b5f86c4df4a07e1d36987a05e56cd8a5301316
FaceXModel/identity075.obj 2559369 fe7678ed6e903b01b52d977eed4dcfcfa2e9ac5b4ae7949cc3a40249cebe3e0e
FaceXModel/identity076.obj 2558888 f059cbad69acbd5d21f149c362df502165ac2edc234633c9f951d7ee16c18e44
FaceXModel/identity077.obj 2559419 7d82c57e39e1f2e999e78f19a07ff7a407bdc1b22505b9519c26b54ec0d71bfb
FaceXModel/identity078.obj 2559494 6e18e072ff5718950c215e13434599e21d89cc4ad419aeba9a8988682d051d08
FaceXModel/identity079.obj 2559455 c78769be8238c1e6efa21c84a6149953b10ccc00be67028edf9c345ffde4c53d
FaceXModel/identity080.obj 2559290 c24276693121f87bc47ffd081e4ea624136b7a9ee6186f8a1d4dd79c2c7fb25d
FaceXModel/identity081.obj 2559583 ac84f6861264e7c8bbcd86a1bbc86e5d3ce1d9cdd98adff8ffef6a13e33986fb
FaceXModel/identity082.obj 2559386 33d75dd5d86812bfa22f2360383f25a6ecac69be32ef07a6dedbf28c0433c98e
FaceXModel/identity083.obj 2559207 6bbee0dfed711aa2336ae7614d821752d02e338da45d6f726f2cef1810699e87
FaceXModel/identity084.obj 2559598 7db8e5df79cf7442c232a9184f04feebfb3618e48fcd2c348907a04e7b4485ad
FaceXModel/identity085.obj 2559060 154f0743e1522e1c7f2b9b19cfb31dbc6fc0eadc46188c7097c2045864c81433
FaceXModel/identity086.obj 2559467 c1b7da51297b6cf036cc30585bcc12db6ad00783823657cc7bc7472d98adbf68
FaceXModel/identity087.obj 2559410 d5f123616f1628cfb1cf52faae2a8982d1533c8bf99282e219b682f27260382f
FaceXModel/identity088.obj 2559477 82bb4bdc9c4870ee984327a57cc8b62dce704093dbab3e4270afb8112aaef116
FaceXModel/identity089.obj 2559026 2d462a9844362cbf66b63794555b7aa63353daeec57960f2503540d7b3983e62
FaceXModel/identity090.obj 2559361 05baa39fa4ed9378680b2ad9636facf0f18045bfc1fb2c437e85b9035fd2d3ef
FaceXModel/identity091.obj 2559325 562e6c2e0f5fef6e8bba81c1049adef1d03cf01c55123029e3edcba861d91121
FaceXModel/identity092.obj 2559442 a7ee20c22ba7be28de2eef5878a43decc65b9c215d4087188b690a87201e9103
FaceXModel/identity093.obj 2559308 f7372bd3d4d7b1a107cb2fcc253b10deab0659d39ee1a883ac6352da5ee740ab
FaceXModel/identity094.obj 2559483 ea34d4dcf1934141d6a24fe5fc97c97621e6c2fd36c608b7031d074ab866568b
FaceXModel/identity095.obj 2558959 1ebee650c4db2b4b84fb0f677a1e3f72a565081524813f1c664d8c76367fa4c8
FaceXModel/identity096.obj 2559461 1192407c0209709e6c8edd8dfd6e6d663d471f95a379f83ffc4bae47983d4bfa
FaceXModel/identity097.obj 2559346 a3ba3be2427e8882eacaf658eb6e5781bcfa551bd743ffc753481d3b8bd58845
FaceXModel/identity098.obj 2559357 b8a13585231b382c6d8bb5dd96cd4de5fa5542a8981d4cd63fe39f1c251a5b90
FaceXModel/identity099.obj 2559425 6294bbed0197a06d091d1ad9f586c5f8d90fce4f580350a509749ae688472912
FaceXModel/PupilDilate_L.obj 2642802 ab28968a231bb184b73e4103b6026f22bf2a2201d242b601326d121ee25d285c
FaceXModel/PupilDilate_R.obj 2553162 72a3ad704e509c22a004d279e0a1460e8abafcff0afe1eee5ef794302e42087c
FaceXModel/browDown_L.obj 2557185 d1dcd14fc085a9e258dec62a4bfe4a31d592cce5d8918a3892c20f480653f4c1
FaceXModel/browDown_R.obj 2557221 66a2c72ab64999af168795f27182d011f52b90958c402d719d3ec8ff7d1c8939
FaceXModel/browInnerUp_L.obj 2557407 81fb1625794ea36fb13303234ce06cef798acfdbc489077e22ae195a705bc92e
FaceXModel/browInnerUp_R.obj 2557536 5e66b46cdad89fd1237273db2b885511688cf37636cedfdde432a4844c9109e7
FaceXModel/browOuterUp_L.obj 2557263 022d5342687e51351f4cad6dd1abd42c3bb1b752d0b235bdc7fc588ab0d79c90
FaceXModel/browOuterUp_R.obj 2557349 1e4722060538b274ed49ed872525d770b5bfd9262b7bce1b6310f49356f5b531
FaceXModel/cheekPuff_L.obj 2557393 f53fd2bdeb8e26d0db8a684ab9c095c6bb113b74575dec329facae2799ff18c6
FaceXModel/cheekPuff_R.obj 2557558 cd5b5d0f3a653a1fa31abeb65daf8fd6ffdf83a4d1bf22333a469b13b96fa801
FaceXModel/cheekRaiser_L.obj 2557063 56596066c17425a0446f9ba5566cb574de306792dac8fb8bbe3d6420197e76c5
FaceXModel/cheekRaiser_R.obj 2557174 475ba0a741e74e8343b3b912b90ee6d0fc657196a5b7aeb1c0b6620ddf3781be
FaceXModel/cheekSquint_L.obj 2557264 572fe87f2e0cdd0a7ff868b9173d0ff08ee2bc73bf94c17b603f6e5d5b8fbe26
FaceXModel/cheekSquint_R.obj 2557282 a9afa0aac432159e89eb54dbbb3139864b8cc1c4208c3c0e9c420d0d8050b99a
FaceXModel/eyeBlink_L.obj 2558269 f5ed1c3072a400083b7d4f7f5cb3d73882b7ebb95c3232f957394db8cf7fe19e
FaceXModel/eyeBlink_R.obj 2558238 d281ad0af03e89a70abf1214d52c295b3a279c9b35f6795938c4487f467ca003
FaceXModel/eyeLookDown_L.obj 2556857 e7da4fa6509af5da25fab1a34255889a68f06b90fd37f65c6c05e5bdbbe2f755
FaceXModel/eyeLookDown_R.obj 2557046 ac466de6decf619701f3ee7f80fa7371020d325084b41ad7f4b2840e232abf83
FaceXModel/eyeLookIn_L.obj 2556734 1e037332bc059a95d05fcb24728ae297a2d4d268ff0cf623d3647d2a4f86bd31
FaceXModel/eyeLookIn_R.obj 2556912 3d64db0e51ad28e76eff56217da401c5ee563b5e76a207cb192046465bbab14a
FaceXModel/eyeLookOut_L.obj 2556671 235739695136c40b7a2c3239a100ff75b7bfc271ae195aeb55330848c999c9c8
FaceXModel/eyeLookOut_R.obj 2556899 ac10dfa83ccaca7fd76fe96d74f8cbc80582e2ef914d1092827b54f88125650e
FaceXModel/eyeLookUp_L.obj 2556663 72ed342df43489a76e9d468df3ca7f48328f41c924af0c03d88fde9905d82848
FaceXModel/eyeLookUp_R.obj 2556887 d8ade1cab9f7f0c4ef6ec007f33e9c9df90a58c666b9aac5a784192cd389e899
FaceXModel/eyeSquint_L.obj 2557184 ecb8244f083cf55fa9f0277427b8213315176a624d9ac3a09b533c7fbc68917e
FaceXModel/eyeSquint_R.obj 2557220 0dffbbc651b9cdbc346ead32ba102051200c72ed8a93e7b33f07149e18390b8a
FaceXModel/eyeWide_L.obj 2556638 015a995b0f09783683f5575af7e4c939cd758d194d7ca2e8ffacb9ddbabf0078
FaceXModel/eyeWide_R.obj 2556824 4b8207f6013a751ae35affba62cc70bd6b53e046bbe48e8fd5a150450a7789ed
FaceXModel/jawForward.obj 2558382 a0126b2926b69540f478e4c48f05e370868050e6c33718e53c2f17e190a3b239
FaceXModel/jawLeft.obj 2557576 5af90cd941660fb0116948866414e4321035de754b7ebec787f8144445d2d9e9
FaceXModel/jawOpen.obj 2558596 8d84355e10f48b05550980cee385bcd426f4797090da76a20de0535bb2f99f4a
FaceXModel/jawRight.obj 2558778 d719335ad69a8f18797501d4728910c7a467aecbbae260923192b1bf242eec97
FaceXModel/mouthClose.obj 2558396 4a44b94c269407cf1171483d87d99d2cbdea9c66242aabf2ad0f57cb785aa193
FaceXModel/mouthDimple_L.obj 2557203 189f6e01adbf1e13147fe4d505d1f3006e5ce4590ae150064b810274093d29b0
FaceXModel/mouthDimple_R.obj 2557190 4cf674b98d6d34a16fab462fbd9ecb2cb5e39ccaf3f50459b9ac7d59fbd6a215
FaceXModel/mouthFrown_L.obj 2557212 1bfd720ad024e5805ac8472df170c2c96c09e817e02b66f916057d6e2d31ee9b
FaceXModel/mouthFrown_R.obj 2557343 ae3da92fa1dc70010c6bec810338d740287c71b8730694c97876cab5af241f74
FaceXModel/mouthFunnel.obj 2558785 d4f1dba04c1af5fc37452c88cc54a72f1133296c26d9abe0f8adb74dc5c2577f
FaceXModel/mouthLeft.obj 2557806 01fb69aa8ac07c5762719c9bb2eec5372652c9f1e73509a63d01e7e60e28b885
FaceXModel/mouthLowerDown_L.obj 2557198 8847660d51e2a72f2bce6ce9add7d58abab1cef967420db83056891291c0b2de
FaceXModel/mouthLowerDown_R.obj 2557217 b5143ed50d41c91d80ddc8b565f6274eaf514509ec6f895797db34ca92a85b68
FaceXModel/mouthPress_L.obj 2557371 de2bdaf2fa7199294ff7a281cd8f6647bf5ca9a6f84588bd7f7779fff4c61396
FaceXModel/mouthPress_R.obj 2557400 ca8d9973b3231e51b8b76d3e7af7f7f3432959b7c37148fc25e7c643252847b6
FaceXModel/mouthPucker.obj 2558649 9929c31025667683809f70df7dce612f72e3acfc7f9e8acb939f6636509dbc5c
FaceXModel/mouthRight.obj 2559046 e3faaf5ed51715e77122d76e8187d5ba83ea9f54e15e29c52e64f26c52e66bda
FaceXModel/mouthRollLower.obj 2558326 1f577e1129eef4f9e9dc26aa739c6d0f15b27253dee89af3428db6816666e910
FaceXModel/mouthRollUpper.obj 2558554 a69ec7407adfd6a5f4c818179bb4604d9e506c07671976f75ac33ef8f54a1bb0
FaceXModel/mouthShrugLower.obj 2558293 1eedd7831b0408bdcbc9aefe23b11803c54f81da5fc9be1fe81fc7a5117c0b88
FaceXModel/mouthShrugUpper.obj 2645083 2bd3e3f1568366f2fd84717f0f63aee9f56eed4c303fc4f234aadd81d430032c
FaceXModel/mouthSmile_L.obj 2556954 91794e73cef330f1c7d1f4541723544708536b39d5dd6ed35fd8f83f676b7af4
FaceXModel/mouthSmile_R.obj 2556994 3fb3de3da9f8358edbb933a65ce6e44c25a2501f30dcb240daea725b68adac84
FaceXModel/mouthStretch_L.obj 2644789 9187105730bad43023c63e2a91c979091b9289dd8fc1b587885412b8f7a3d2b7
FaceXModel/mouthStretch_R.obj 2556437 d985452085a19d6b3da397ca2cd2f938d8e08761d2e684e87640f3639bdf5f6d
FaceXModel/mouthUpperUp_L.obj 2645019 d49483aca6cbbb7a559edf4865aec62970560ddf3a0d34e5b208488bff59f722
FaceXModel/mouthUpperUp_R.obj 2556207 299e3da0f36ca80c0c74e51900b67bfe6bb5b0101aaf46ce30075064c26a7f02
FaceXModel/noseSneer_L.obj 2557159 47c5d66ddc1ba146480f0e43b1084f439e0e7d2af31bcec3e6a3bffc420ffa4d
FaceXModel/noseSneer_R.obj 2557058 c384c41331124b9cd4b99c1bbe8aef56318cae2b8db6ff0f573a7347ebbe8caa
"""
#: (path under BASE, size in bytes, SHA-256) of every file fetched, in the order fetched
FILES = tuple((rel, int(size), digest) for rel, size, digest in (line.split() for line in _PINNED.splitlines()))
#: bytes of the whole download
TOTAL_BYTES = sum(size for _, size, _ in FILES)
CHUNK = 1 << 16


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _network_error(url: str, what: str) -> ShapespaceError:
    """The one-line error of a download that could not reach or read ``url``."""
    return ShapespaceError(f"{url}: {what}; {OFFLINE_HINT}")


def _open(url: str, have: int, timeout: float):
    """The response to a GET of ``url`` from byte ``have`` on; None when nothing is left to send."""
    req = urllib.request.Request(url, headers={"Range": f"bytes={have}-"} if have else {})
    try:
        return urllib.request.urlopen(req, timeout=timeout)
    except urllib.error.HTTPError as exc:
        if exc.code == 416 and have:             # nothing left to send: the part is complete (or wrong)
            return None
        if exc.code in (301, 302, 303, 307, 308):       # urllib gave up: a redirect loop
            raise _network_error(url, f"the server redirects in a loop (HTTP {exc.code})") from None
        reason = f" {' '.join(str(exc.reason).split())}" if exc.reason else ""
        raise _network_error(url, f"HTTP {exc.code}{reason}") from None
    except (urllib.error.URLError, OSError, http.client.HTTPException) as exc:
        reason = getattr(exc, "reason", None) or exc
        text = one_line(reason) if isinstance(reason, BaseException) else " ".join(str(reason).split())
        raise _network_error(url, f"cannot download ({text})") from None


def _fetch(url: str, part: Path, size: int, report, timeout: float) -> None:
    """Stream ``url`` into ``part``, resuming after the bytes already there.

    ``report(n)`` is called with the bytes of ``part`` so far."""
    have = part.stat().st_size if part.is_file() else 0
    if have > size:
        part.unlink()
        have = 0
    if have == size:
        return
    resp = _open(url, have, timeout)
    if resp is None:
        return
    with resp:
        append = have and resp.status == 206 and resp.headers.get("Content-Range", "").startswith(f"bytes {have}-")
        done = have if append else 0
        length = resp.headers.get("Content-Length")
        if length is not None and length.isdigit() and done + int(length) != size:
            part.unlink(missing_ok=True)
            raise ShapespaceError(f"{url}: the server has {done + int(length)} bytes, expected {size} "
                                  f"(pinned to ICT-FaceKit {COMMIT}); nothing was kept; {OFFLINE_HINT}")
        try:
            with open(part, "ab" if append else "wb") as fh:
                while True:
                    block = resp.read(CHUNK)
                    if not block:
                        break
                    done += len(block)
                    if done > size:
                        fh.close()
                        part.unlink(missing_ok=True)
                        raise ShapespaceError(f"{url}: the server sends more than the expected {size} bytes "
                                              f"(pinned to ICT-FaceKit {COMMIT}); nothing was kept; {OFFLINE_HINT}")
                    fh.write(block)
                    report(done)
                if done < size:
                    raise ConnectionError("the connection closed early")
        except (OSError, urllib.error.URLError, http.client.HTTPException) as exc:
            if part.is_file() and part.stat().st_size == 0:
                part.unlink(missing_ok=True)
            raise ShapespaceError(f"{url}: download interrupted after {done} of {size} bytes "
                                  f"({type(exc).__name__}); run it again to resume, or {OFFLINE_HINT}") from None


def download_source(url: str | None = None, dest=None, progress=None, timeout: float = 60.0,
                    files=None) -> Path:
    """Fetch and verify :data:`FILES`; return the folder holding them (upstream layout).

    Parameters
    ----------
    url : str, optional
        Base URL (``BASE/<path>`` is fetched); default :data:`DEFAULT_URL`.
    dest : path, optional
        Destination folder; default ``<store>/sources/ict-facekit``.
    progress : callable(stage, done, total), optional
        Bytes of the whole download: ``stage`` is the file being fetched,
        ``done`` the bytes here so far (files already verified included) of
        ``total`` (the sizes of ``files`` summed).
    timeout : float
        Seconds to wait for a connection or data.
    files : sequence of (path, size, sha256), optional
        What to fetch; default :data:`FILES`.

    Raises
    ------
    ShapespaceError
        One line: a network error or an HTTP error (saying what to do instead:
        :data:`OFFLINE_HINT`), a size or SHA-256 mismatch (the bad file is
        removed; files already verified are kept).
    """
    files = FILES if files is None else tuple(files)
    base = (url or DEFAULT_URL).rstrip("/")
    folder = Path(dest) if dest is not None else sources_folder() / DOWNLOADED
    created = _missing_folders(folder, files)
    try:
        _fetch_all(base, folder, files, progress, timeout)
    except BaseException:
        _remove_if_empty(created)           # a failed first download leaves no empty folders
        raise
    return folder


def bytes_here(dest=None, files=None) -> tuple[int, int]:
    """What an earlier download left: (bytes already here, files complete), by their sizes.

    Counts each file of ``files`` (default :data:`FILES`) of its pinned size and
    each part file an interrupted download left (``download_source`` then
    checks their SHA-256); ``(0, 0)`` for a first download."""
    files = FILES if files is None else files
    folder = Path(dest) if dest is not None else sources_folder() / DOWNLOADED
    have = complete = 0
    for rel, size, _ in files:
        target = folder / rel
        try:
            if target.is_file() and target.stat().st_size == size:
                have, complete = have + size, complete + 1
                continue
            part = target.with_name(target.name + ".part")
            if part.is_file():
                have += min(part.stat().st_size, size)
        except OSError:
            continue
    return have, complete


def _missing_folders(folder: Path, files) -> list:
    """The folders a download of ``files`` into ``folder`` would create, deepest first."""
    wanted = {folder, *((folder / rel).parent for rel, _, _ in files)}
    missing = set()
    for d in wanted:
        while not d.exists() and d not in missing:
            missing.add(d)
            d = d.parent
    return sorted(missing, key=lambda d: len(d.parts), reverse=True)


def _remove_if_empty(folders) -> None:
    for d in folders:
        try:
            d.rmdir()                       # only empty ones: what was fetched stays
        except OSError:
            pass


def _fetch_all(base: str, folder: Path, files, progress, timeout: float) -> None:
    """Fetch, check and move into place each of ``files`` not already in ``folder``."""
    total = sum(size for _, size, _ in files)
    before = 0                              # bytes of the files already dealt with
    for rel, size, digest in files:
        target = folder / rel
        name = Path(rel).name
        if not (target.is_file() and target.stat().st_size == size and _sha256(target) == digest):
            try:
                target.parent.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise ShapespaceError(f"{target.parent}: cannot create ({exc.strerror})") from None
            part = target.with_name(target.name + ".part")
            file_url = f"{base}/{rel}"
            report = (lambda n, b=before, s=name: progress(s, b + n, total)) if progress else (lambda n: None)
            _fetch(file_url, part, size, report, timeout)
            got = _sha256(part) if part.is_file() else ""
            if got != digest:
                have = part.stat().st_size if part.is_file() else 0
                part.unlink(missing_ok=True)
                what = (f"{have} bytes, expected {size}" if have != size
                        else f"SHA-256 {got[:12]}..., expected {digest[:12]}...")
                raise ShapespaceError(f"{file_url}: {what} (pinned to ICT-FaceKit {COMMIT}); the file was removed")
            os.replace(part, target)
        before += size
        if progress:
            progress(name, before, total)


def manifest_entries(folder) -> list[tuple[str, int, str]]:
    """The :data:`FILES` entries of an ICT-FaceKit clone (or a folder holding its ``FaceXModel``).

    ``LICENSE``, the neutral head, ``vertex_indices.json``, the material file,
    every ``identityNNN.obj`` and every expression OBJ, in :data:`FILES`' order."""
    root = Path(folder)
    fx = root / "FaceXModel"
    if not (fx / "generic_neutral_mesh.obj").is_file():
        raise ShapespaceError(f"{root}: no FaceXModel/generic_neutral_mesh.obj (not an ICT-FaceKit clone)")
    paths = [root / "LICENSE", fx / "generic_neutral_mesh.obj", fx / "vertex_indices.json",
             fx / "ICTFaceModelMaterial.mtl"]
    objs = sorted(p for p in fx.glob("*.obj") if p.name != "generic_neutral_mesh.obj")
    paths += [p for p in objs if re.fullmatch(r"identity\d+\.obj", p.name)]
    paths += [p for p in objs if not re.fullmatch(r"identity\d+\.obj", p.name)]
    return [(p.relative_to(root).as_posix(), p.stat().st_size, _sha256(p)) for p in paths if p.is_file()]


if __name__ == "__main__":           # pin another commit: python -m shapespace.store.download CLONE
    for entry in manifest_entries(sys.argv[1]):
        print(" ".join(map(str, entry)))
